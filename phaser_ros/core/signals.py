"""Setpoint and test signals (batch arrays and a streaming generator).

Conventions
-----------
* Amplitudes are **peak** values (half the peak-to-peak), in the unit of the
  signal; frequencies in Hz; times in seconds; sampling rate ``fs_hz``.
* Sample ``k`` of a batch signal is at ``t = k / fs_hz``; a signal of
  duration ``D`` has ``round(D * fs_hz) + 1`` samples (both ends included).
* **Periodic signals start at a reversal**, at their minimum ``offset - A``:
  ``sine`` is ``offset - A cos(2 pi f t + phase)``, i.e. a sine shifted by
  -90 deg so that ``phase_deg = 0`` starts at the minimum.  The first
  ascending half-period is then the initial branch of the hysteresis, and
  every following max -> min -> max cycle is a clean loop for
  :mod:`phaser_ros.core.measures`.  (The signal jumps from rest to
  ``offset - A`` at ``t = 0``: start the plant there, or ramp it first.)
* Composite signals (``fig18_plateaus``, ``stepped_sine_plan``) are chains of
  pieces joined with half-cosine transitions (zero slope at both ends, so the
  chain is continuous with a continuous first derivative).  After their end
  they hold their final value.
* :class:`SetpointGenerator` evaluates the same formulas one time at a time
  with plain floats (for the ROS setpoint node): ``value(k / fs_hz)`` equals
  sample ``k`` of the batch function to rounding (1e-12 relative).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np

from .checks import finite

__all__ = [
    "Plateau",
    "Segment",
    "SetpointGenerator",
    "sine",
    "triangle",
    "steps",
    "fig18_plateaus",
    "fig18_continuous",
    "log_sweep",
    "stepped_sine_plan",
]

_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------
# validation


def _pos(name: str, v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}") from None
    if not (math.isfinite(x) and x > 0.0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return x


def _amp(name: str, v: Any) -> float:
    x = finite(name, v)
    if x < 0.0:
        raise ValueError(f"{name} must be >= 0 (a peak amplitude), got {v!r}")
    return x


def _freq(name: str, v: Any, fs: Optional[float]) -> float:
    f = _pos(name, v)
    if fs is not None and not f < fs / 2.0:
        raise ValueError(f"{name}={v!r} Hz is not below the Nyquist frequency {fs / 2.0} Hz")
    return f


def _list(name: str, v: Any, check) -> list[float]:
    arr = np.atleast_1d(np.asarray(v, dtype=float))
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D sequence, got {v!r}")
    return [check(f"{name}[{i}]", x) for i, x in enumerate(arr.tolist())]


def _time_axis(duration_s: Any, fs_hz: Any) -> tuple[np.ndarray, float]:
    fs = _pos("fs_hz", fs_hz)
    d = _pos("duration_s", duration_s)
    n = int(round(d * fs)) + 1
    return np.arange(n) / fs, fs


# --------------------------------------------------------------------------
# periodic and swept signals


def sine(amplitude: float, f_hz: float, duration_s: float, fs_hz: float,
         offset: float = 0.0, phase_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Return a sinusoid that starts at its minimum (a reversal).

    ``r(t) = offset - A cos(2 pi f t + phase)``.

    Parameters
    ----------
    amplitude : float
        Peak amplitude ``A >= 0``.
    f_hz : float
        Frequency, Hz, below the Nyquist frequency ``fs_hz / 2``.
    duration_s : float
        Duration, s (samples at ``0 .. duration`` inclusive).
    fs_hz : float
        Sampling rate, Hz.
    offset : float, optional
        Mean value.
    phase_deg : float, optional
        Phase advance, degrees; 0 starts at the minimum, 90 at the offset
        rising (a plain sine).

    Returns
    -------
    t : ndarray
        Sample times, s.
    r : ndarray
        Signal.

    Examples
    --------
    >>> t, r = sine(2.0, 1.0, 1.0, 4.0)
    >>> (r.round(12) + 0.0).tolist()
    [-2.0, 0.0, 2.0, 0.0, -2.0]
    """
    a = _amp("amplitude", amplitude)
    t, fs = _time_axis(duration_s, fs_hz)
    f = _freq("f_hz", f_hz, fs)
    off = finite("offset", offset)
    ph = math.radians(finite("phase_deg", phase_deg))
    return t, off - a * np.cos(_TWO_PI * f * t + ph)


def _tri_unit(p):
    return 1.0 - 4.0 * np.abs((p - np.floor(p)) - 0.5)


def triangle(amplitude: float, f_hz: float, duration_s: float, fs_hz: float,
             offset: float = 0.0, phase_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Return a triangle wave that starts at its minimum (a reversal).

    Linear from ``offset - A`` at ``t = 0`` to ``offset + A`` at half a period.

    Parameters
    ----------
    amplitude, f_hz, duration_s, fs_hz, offset, phase_deg
        As for :func:`sine` (``phase_deg`` advances the wave, 360 = one period).

    Returns
    -------
    t, r : ndarray

    Examples
    --------
    >>> t, r = triangle(1.0, 1.0, 1.0, 4.0)
    >>> r.tolist()
    [-1.0, 0.0, 1.0, 0.0, -1.0]
    """
    a = _amp("amplitude", amplitude)
    t, fs = _time_axis(duration_s, fs_hz)
    f = _freq("f_hz", f_hz, fs)
    off = finite("offset", offset)
    ph = finite("phase_deg", phase_deg) / 360.0
    return t, off + a * _tri_unit(f * t + ph)


def _check_sweep(f1_hz, f2_hz, fs):
    f1 = _freq("f1_hz", f1_hz, fs)
    f2 = _freq("f2_hz", f2_hz, fs)
    if not f1 < f2:
        raise ValueError(f"f1_hz must be below f2_hz, got f1_hz={f1_hz!r} >= f2_hz={f2_hz!r}")
    return f1, f2


def _log_phase(t, f0, f1, T):
    """Phase (rad) of an exponential chirp from f0 at t=0 to f1 at t=T."""
    rho = f1 / f0
    if rho == 1.0:
        return _TWO_PI * f0 * t
    lr = math.log(rho)
    return (_TWO_PI * f0 * T / lr) * (np.exp((lr / T) * t) - 1.0)


def _log_phase_scalar(t, f0, f1, T):
    rho = f1 / f0
    if rho == 1.0:
        return _TWO_PI * f0 * t
    lr = math.log(rho)
    return (_TWO_PI * f0 * T / lr) * (math.exp((lr / T) * t) - 1.0)


def log_sweep(amplitude: float, f1_hz: float, f2_hz: float, duration_s: float,
              fs_hz: float, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Return an exponential (logarithmic) sine sweep starting at its minimum.

    ``r(t) = offset - A cos(phi(t))`` with instantaneous frequency
    ``f1 (f2/f1)^(t/T)``, from ``f1_hz`` at ``t = 0`` to ``f2_hz`` at ``t = T``.

    Parameters
    ----------
    amplitude : float
        Peak amplitude.
    f1_hz, f2_hz : float
        Start and end frequencies, Hz, ``0 < f1 < f2 < fs_hz / 2``.
    duration_s : float
        Sweep duration ``T``, s.
    fs_hz : float
        Sampling rate, Hz.
    offset : float, optional
        Mean value.

    Returns
    -------
    t, r : ndarray

    Examples
    --------
    >>> t, r = log_sweep(1.0, 1.0, 10.0, 2.0, 100.0)
    >>> float(r[0]), t.size
    (-1.0, 201)
    """
    a = _amp("amplitude", amplitude)
    t, fs = _time_axis(duration_s, fs_hz)
    f1, f2 = _check_sweep(f1_hz, f2_hz, fs)
    off = finite("offset", offset)
    T = float(duration_s)
    te = np.minimum(t, T)  # the last sample may round past T: hold, as the generator does
    return t, off - a * np.cos(_log_phase(te, f1, f2, T))


def fig18_continuous(amplitude_start: float, amplitude_end: float, f_start_hz: float,
                     f_end_hz: float, duration_s: float, fs_hz: float,
                     offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Return the paper's Fig. 18 signal in continuous form.

    An alternating signal whose amplitude decays exponentially from
    ``amplitude_start`` to ``amplitude_end`` while its frequency rises
    exponentially from ``f_start_hz`` to ``f_end_hz`` (a chirp with a
    decaying envelope): ``r = offset - A(t) cos(phi(t))``, starting at its
    minimum ``offset - amplitude_start``.

    Parameters
    ----------
    amplitude_start, amplitude_end : float
        Peak amplitudes at ``t = 0`` and ``t = duration_s`` (> 0).
    f_start_hz, f_end_hz : float
        Frequencies at start and end, Hz (> 0, below ``fs_hz / 2``).
    duration_s : float
        Duration, s.
    fs_hz : float
        Sampling rate, Hz.
    offset : float, optional
        Mean value.

    Returns
    -------
    t, r : ndarray

    Notes
    -----
    Every minor loop of this signal is nested in the previous one, the
    situation where a variable phaser helps (paper Sec. VIII-B).

    Examples
    --------
    >>> t, r = fig18_continuous(3.0, 1.0, 0.5, 2.0, 10.0, 100.0)
    >>> float(r[0]), round(float(np.abs(r[-200:]).max()), 1) < 1.5
    (-3.0, True)
    """
    a0 = _pos("amplitude_start", amplitude_start)
    a1 = _pos("amplitude_end", amplitude_end)
    t, fs = _time_axis(duration_s, fs_hz)
    f0 = _freq("f_start_hz", f_start_hz, fs)
    f1 = _freq("f_end_hz", f_end_hz, fs)
    off = finite("offset", offset)
    T = float(duration_s)
    te = np.minimum(t, T)
    env = a0 * np.exp((math.log(a1 / a0) / T) * te)
    return t, off - env * np.cos(_log_phase(te, f0, f1, T))


# --------------------------------------------------------------------------
# piecewise signals


class _Pieces:
    """A chain of pieces on [starts[j], starts[j+1]); final value held after t_end.

    Piece kinds: ('cos', offset, c, w) -> offset + c cos(w tau);
    ('half', mid, half, w) -> mid + half cos(w tau)  (same formula, separate for
    readability); ('const', level) -> level.  tau = t - start.
    """

    def __init__(self) -> None:
        self.starts: list[float] = []
        self.params: list[tuple] = []
        self.t_end = 0.0
        self.final = 0.0

    def add(self, t0: float, kind: str, *p: float) -> None:
        self.starts.append(t0)
        self.params.append((kind,) + p)

    def value(self, t: float) -> float:
        if t >= self.t_end:
            return self.final
        j = bisect_right(self.starts, t) - 1
        if j < 0:
            j = 0
        p = self.params[j]
        if p[0] == "const":
            return p[1]
        return p[1] + p[2] * math.cos(p[3] * (t - self.starts[j]))

    def sample(self, t: np.ndarray) -> np.ndarray:
        r = np.empty(t.size)
        j = np.searchsorted(np.asarray(self.starts), t, side="right") - 1
        j = np.maximum(j, 0)
        bounds = np.searchsorted(j, np.arange(len(self.starts) + 1), side="left")
        for i, p in enumerate(self.params):
            sl = slice(bounds[i], bounds[i + 1])
            if p[0] == "const":
                r[sl] = p[1]
            else:
                r[sl] = p[1] + p[2] * np.cos(p[3] * (t[sl] - self.starts[i]))
        r[t >= self.t_end] = self.final
        return r


@dataclass(frozen=True)
class Plateau:
    """One constant-(amplitude, frequency) plateau of :func:`fig18_plateaus`.

    Attributes
    ----------
    start, stop : int
        Sample range ``[start, stop)``: ``start`` is the first input maximum
        of the plateau, ``stop - 1`` its last maximum, so ``r[start:stop]``
        holds exactly ``periods`` whole loops max -> min -> max.
    amplitude : float
        Peak amplitude.
    frequency_hz : float
        Realized frequency, Hz (see ``snap``).
    requested_frequency_hz : float
        Frequency asked for, Hz.
    periods : int
        Whole periods (loops) in the plateau.
    """

    start: int
    stop: int
    amplitude: float
    frequency_hz: float
    requested_frequency_hz: float
    periods: int

    @property
    def slice(self) -> slice:
        """``slice(start, stop)``."""
        return slice(self.start, self.stop)


def _snap_half(f: float, fs: float, snap: bool, name: str) -> float:
    """Half period, s (a whole number of samples if snap)."""
    if not snap:
        return 0.5 / f
    nh = int(round(fs / (2.0 * f)))
    if nh < 2:
        raise ValueError(
            f"{name}={f!r} Hz leaves fewer than 2 samples per half period at fs_hz={fs!r}")
    return nh / fs


def _fig18_pieces(amplitudes, frequencies_hz, periods_per_plateau, fs_hz, offset, snap):
    if fs_hz is None:
        raise ValueError("fs_hz is required")
    fs = _pos("fs_hz", fs_hz)
    amps = _list("amplitudes", amplitudes, _pos)
    freqs = _list("frequencies_hz", frequencies_hz, lambda n, v: _freq(n, v, fs))
    if len(amps) != len(freqs):
        raise ValueError(f"amplitudes and frequencies_hz must have the same length, "
                         f"got {len(amps)} and {len(freqs)}")
    if isinstance(periods_per_plateau, bool) or int(periods_per_plateau) != periods_per_plateau \
            or periods_per_plateau < 3:
        raise ValueError(f"periods_per_plateau must be an integer >= 3, got {periods_per_plateau!r}")
    k = int(periods_per_plateau)
    off = finite("offset", offset)
    pc = _Pieces()
    halves = [_snap_half(f, fs, snap, f"frequencies_hz[{i}]") for i, f in enumerate(freqs)]
    # sample-exact boundaries: accumulate in samples when snapping
    t0 = 0.0
    n0 = 0
    marks = []  # (t_first_max, t_last_max)

    def adv(nh_s: float, mult: int):
        nonlocal t0, n0
        if snap:
            n0 += mult * int(round(nh_s * fs))
            t0 = n0 / fs
        else:
            t0 += mult * nh_s

    prev_top = None
    for i, (a, h) in enumerate(zip(amps, halves)):
        w = math.pi / h
        lo = off - a
        hi = off + a
        if prev_top is None:
            start_level = lo  # signal starts at the minimum of the first plateau
        else:
            # half-cosine from the previous maximum down to this plateau's minimum
            pc.add(t0, "half", 0.5 * (prev_top + lo), 0.5 * (prev_top - lo), w)
            adv(h, 1)
            start_level = lo
        # rise to the first maximum
        pc.add(t0, "half", 0.5 * (start_level + hi), 0.5 * (start_level - hi), w)
        adv(h, 1)
        t_first = t0
        pc.add(t0, "cos", off, a, w)
        adv(h, 2 * k)
        marks.append((t_first, t0))
        prev_top = hi
    # final descent to the last minimum, which confirms the last maximum
    a, h = amps[-1], halves[-1]
    pc.add(t0, "half", off, a, math.pi / h)
    adv(h, 1)
    pc.t_end = t0
    pc.final = off - a
    # the last sample is at or just after the end (holding the final minimum)
    n_total = (n0 if snap else int(math.ceil(t0 * fs - 1e-9))) + 1
    plateaus = []
    for i, (tf, tl) in enumerate(marks):
        s = int(math.ceil(tf * fs - 1e-9))
        e = int(math.floor(tl * fs + 1e-9))
        plateaus.append(Plateau(s, e + 1, amps[i], 0.5 / halves[i], freqs[i], k))
    return pc, n_total, fs, plateaus


def fig18_plateaus(amplitudes: Sequence[float], frequencies_hz: Sequence[float],
                   periods_per_plateau: int = 3, fs_hz: Optional[float] = None,
                   offset: float = 0.0, *, snap: bool = True
                   ) -> tuple[np.ndarray, np.ndarray, list[Plateau]]:
    """Return the paper's Fig. 18 test signal as stepped plateaus.

    An alternating signal of decreasing amplitude and increasing frequency,
    here as plateaus: each (amplitude, frequency) pair is held for
    ``periods_per_plateau`` whole periods that start and end at an input
    maximum, so each plateau contains exactly that many clean loops.

    Layout: start at ``offset - A_0``, half-cosine up to ``offset + A_0``;
    plateau 0 (``offset + A_0 cos``, whole periods); for each next plateau a
    transition loop (half-cosine down from ``offset + A_j`` to
    ``offset - A_{j+1}``, half-cosine up to ``offset + A_{j+1}``), then the
    plateau; finally a half-cosine down to ``offset - A_last`` that confirms
    the last maximum.  Transitions use the half period of the coming
    plateau.

    Parameters
    ----------
    amplitudes : sequence of float
        Peak amplitude of each plateau (> 0), typically decreasing.
    frequencies_hz : sequence of float
        Frequency of each plateau, Hz, typically increasing; below Nyquist.
    periods_per_plateau : int, optional
        Whole periods per plateau, >= 3.
    fs_hz : float
        Sampling rate, Hz (required).
    offset : float, optional
        Mean value.
    snap : bool, optional
        If True (default) every half period is rounded to a whole number of
        samples, so every reversal falls exactly on a sample (exact loop
        extrema); the realized frequency ``fs / (2 round(fs / 2f))`` is
        reported in :attr:`Plateau.frequency_hz`.  If False frequencies are
        exact and reversals fall between samples.

    Returns
    -------
    t : ndarray
        Sample times, s.
    r : ndarray
        Signal.
    plateaus : list of Plateau
        Sample range ``[start, stop)`` (first to last maximum inclusive),
        amplitude and frequency of each plateau.

    Examples
    --------
    >>> t, r, pl = fig18_plateaus([2.0, 1.0], [1.0, 2.0], 3, fs_hz=100.0)
    >>> [(p.start, p.stop, p.amplitude, p.frequency_hz) for p in pl]
    [(50, 351, 2.0, 1.0), (400, 551, 1.0, 2.0)]
    >>> float(r[0]), float(r[50]), float(r[-1])
    (-2.0, 2.0, -1.0)
    """
    pc, n, fs, plateaus = _fig18_pieces(amplitudes, frequencies_hz, periods_per_plateau,
                                        fs_hz, offset, snap)
    t = np.arange(n) / fs
    return t, pc.sample(t), plateaus


@dataclass(frozen=True)
class Segment:
    """One (amplitude, frequency) cell of :func:`stepped_sine_plan`.

    Attributes
    ----------
    start : int
        First sample (an input minimum, ``offset - amplitude``).
    measure_start : int
        First sample of the measurement window (after ``settle_periods``).
    stop : int
        End of the segment (exclusive); ``[measure_start, stop)`` spans
        ``measure_periods`` periods to within one sample.
    amplitude : float
        Peak amplitude.
    frequency_hz : float
        Frequency, Hz (exact, not snapped).
    settle_periods, measure_periods : int
        Periods for settling and for measuring.
    """

    start: int
    measure_start: int
    stop: int
    amplitude: float
    frequency_hz: float
    settle_periods: int
    measure_periods: int

    @property
    def measure_slice(self) -> slice:
        """``slice(measure_start, stop)``."""
        return slice(self.measure_start, self.stop)

    @property
    def slice(self) -> slice:
        """``slice(start, stop)``."""
        return slice(self.start, self.stop)


def _nonneg_int(name, v, minimum):
    if isinstance(v, bool) or int(v) != v or v < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v!r}")
    return int(v)


def _plan_pieces(amplitudes, frequencies_hz, periods, fs_hz, settle_periods, offset):
    if fs_hz is None:
        raise ValueError("fs_hz is required")
    fs = _pos("fs_hz", fs_hz)
    amps = _list("amplitudes", amplitudes, _pos)
    freqs = _list("frequencies_hz", frequencies_hz, lambda n, v: _freq(n, v, fs))
    if isinstance(periods, (tuple, list)):
        if len(periods) != 2:
            raise ValueError(f"periods must be an int or (settle, measure), got {periods!r}")
        settle_periods, periods = periods
    P = _nonneg_int("periods", periods, 1)
    S = _nonneg_int("settle_periods", settle_periods, 0)
    off = finite("offset", offset)
    pc = _Pieces()
    segs = []
    n0 = 0
    prev_low = None
    for a in amps:
        for f in freqs:
            lo = off - a
            if prev_low is not None and prev_low != lo:
                # half-cosine transition between the two minima (half period of f)
                nh = max(1, int(round(fs / (2.0 * f))))
                pc.add(n0 / fs, "half", 0.5 * (prev_low + lo), 0.5 * (prev_low - lo), math.pi * fs / nh)
                n0 += nh
            n_set = int(round(S * fs / f))
            n_seg = int(round((S + P) * fs / f))
            pc.add(n0 / fs, "cos", off, -a, _TWO_PI * f)
            segs.append(Segment(n0, n0 + n_set, n0 + n_seg, a, f, S, P))
            n0 += n_seg
            prev_low = lo
    pc.t_end = n0 / fs
    pc.final = prev_low
    return pc, n0 + 1, fs, segs


def stepped_sine_plan(amplitudes: Sequence[float], frequencies_hz: Sequence[float],
                      periods: Any = 3, fs_hz: Optional[float] = None, *,
                      settle_periods: int = 2, offset: float = 0.0
                      ) -> tuple[np.ndarray, np.ndarray, list[Segment]]:
    """Return a stepped-sine test plan: per amplitude, per frequency, settle + measure.

    For each amplitude (outer loop) and each frequency (inner loop) a segment
    ``offset - A cos(2 pi f tau)`` of ``settle_periods + periods`` periods,
    starting at its minimum on a sample; consecutive segments of different
    amplitude are joined by a half-cosine between the two minima (half a
    period of the next frequency).  Frequencies are exact; segment lengths
    are rounded to whole samples, so a segment may end up to half a sample
    away from its last minimum.

    Parameters
    ----------
    amplitudes : sequence of float
        Peak amplitudes (> 0).
    frequencies_hz : sequence of float
        Frequencies, Hz, below ``fs_hz / 2``.
    periods : int or (int, int), optional
        Measured periods per cell (>= 1), or ``(settle_periods, periods)``.
    fs_hz : float
        Sampling rate, Hz (required).
    settle_periods : int, optional
        Periods discarded for settling before the measurement (>= 0).
    offset : float, optional
        Mean value.

    Returns
    -------
    t : ndarray
        Sample times, s.
    r : ndarray
        Signal.
    segments : list of Segment
        One per (amplitude, frequency), in order, with sample ranges.

    Examples
    --------
    >>> t, r, segs = stepped_sine_plan([1.0, 2.0], [1.0, 2.0], 2, fs_hz=100.0, settle_periods=1)
    >>> [(s.start, s.measure_start, s.stop) for s in segs]
    [(0, 100, 300), (300, 350, 450), (500, 600, 800), (800, 850, 950)]
    """
    pc, n, fs, segs = _plan_pieces(amplitudes, frequencies_hz, periods, fs_hz,
                                   settle_periods, offset)
    t = np.arange(n) / fs
    return t, pc.sample(t), segs


def steps(levels: Sequence[float], hold_s: Any, fs_hz: float,
          offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Return a staircase: each level held for ``hold_s`` seconds.

    Parameters
    ----------
    levels : sequence of float
        Successive levels.
    hold_s : float or sequence of float
        Hold time of every level, or one per level, s; each is rounded to a
        whole number (>= 1) of samples.
    fs_hz : float
        Sampling rate, Hz.
    offset : float, optional
        Added to every level.

    Returns
    -------
    t, r : ndarray

    Examples
    --------
    >>> t, r = steps([0.0, 1.0, -1.0], 0.02, 100.0)
    >>> r.tolist()
    [0.0, 0.0, 1.0, 1.0, -1.0, -1.0]
    """
    pc, n, fs = _steps_pieces(levels, hold_s, fs_hz, offset)
    t = np.arange(n) / fs
    return t, pc.sample(t)


def _steps_pieces(levels, hold_s, fs_hz, offset):
    fs = _pos("fs_hz", fs_hz)
    lv = _list("levels", levels, finite)
    off = finite("offset", offset)
    holds = np.atleast_1d(np.asarray(hold_s, dtype=float))
    if holds.size == 1:
        holds = np.full(len(lv), float(holds[0]))
    if holds.ndim != 1 or holds.size != len(lv):
        raise ValueError(f"hold_s must be a scalar or one value per level ({len(lv)}), got {hold_s!r}")
    pc = _Pieces()
    n0 = 0
    for i, (v, hs) in enumerate(zip(lv, holds.tolist())):
        h = _pos(f"hold_s[{i}]", hs)
        nh = int(round(h * fs))
        if nh < 1:
            raise ValueError(f"hold_s[{i}]={hs!r} s is shorter than one sample at fs_hz={fs!r}")
        pc.add(n0 / fs, "const", off + v)
        n0 += nh
    pc.t_end = n0 / fs
    pc.final = off + lv[-1]
    return pc, n0, fs


# --------------------------------------------------------------------------
# streaming


class SetpointGenerator:
    """Streaming setpoint: ``value(t_s)`` of one of the batch signals.

    Parameters
    ----------
    kind : {'sine', 'triangle', 'steps', 'fig18', 'fig18_continuous', 'sweep', 'stepped_sine'}
        Signal family.
    amplitude : float, optional
        Peak amplitude ('sine', 'triangle', 'sweep'; start amplitude of
        'fig18_continuous').
    frequency_hz : float, optional
        Frequency, Hz ('sine', 'triangle'; start frequency of 'sweep' and
        'fig18_continuous').
    offset : float, optional
        Mean value / added offset (all kinds).
    **params
        Kind-specific parameters, as for the batch function:

        * 'sine', 'triangle': ``phase_deg``.
        * 'steps': ``levels``, ``hold_s``, ``fs_hz``.
        * 'fig18': ``amplitudes``, ``frequencies_hz``, ``periods_per_plateau``
          (3), ``fs_hz``, ``snap`` (True).
        * 'fig18_continuous': ``amplitude_end``, ``f_end_hz``, ``duration_s``.
        * 'sweep': ``f2_hz``, ``duration_s`` (``frequency_hz`` is ``f1``).
        * 'stepped_sine': ``amplitudes``, ``frequencies_hz``, ``periods`` (3),
          ``settle_periods`` (2), ``fs_hz``.
        * ``repeat`` (finite kinds, default False): restart at the end
          instead of holding the final value.

    Attributes
    ----------
    duration_s : float or None
        Length of the finite kinds, s; None for the periodic ones.

    Notes
    -----
    ``value(k / fs_hz)`` equals sample ``k`` of the batch function with the
    same parameters to rounding.  Each call is a few float operations (plus
    a bisection for the piecewise kinds).

    Examples
    --------
    >>> g = SetpointGenerator('sine', amplitude=2.0, frequency_hz=1.0)
    >>> round(g.value(0.0), 12), round(g.value(0.5), 12)
    (-2.0, 2.0)
    """

    KINDS = ("sine", "triangle", "steps", "fig18", "fig18_continuous", "sweep", "stepped_sine")

    def __init__(self, kind: str, amplitude: float = 1.0, frequency_hz: float = 1.0,
                 offset: float = 0.0, **params: Any) -> None:
        if kind not in self.KINDS:
            raise ValueError(f"kind must be one of {self.KINDS}, got {kind!r}")
        self.kind = kind
        self.repeat = bool(params.pop("repeat", False))
        self.duration_s: Optional[float] = None
        self._pieces: Optional[_Pieces] = None
        off = finite("offset", offset)
        self._off = off
        if kind in ("sine", "triangle"):
            self._a = _amp("amplitude", amplitude)
            fs = params.pop("fs_hz", None)
            self._f = _freq("frequency_hz", frequency_hz, None if fs is None else _pos("fs_hz", fs))
            ph = finite("phase_deg", params.pop("phase_deg", 0.0))
            self._ph = math.radians(ph) if kind == "sine" else ph / 360.0
        elif kind == "steps":
            pc, _, _ = _steps_pieces(params.pop("levels"), params.pop("hold_s"),
                                     params.pop("fs_hz"), off)
            self._pieces = pc
        elif kind == "fig18":
            pc, _, _, self.plateaus = _fig18_pieces(
                params.pop("amplitudes"), params.pop("frequencies_hz"),
                params.pop("periods_per_plateau", 3), params.pop("fs_hz", None), off,
                params.pop("snap", True))
            self._pieces = pc
        elif kind == "stepped_sine":
            pc, _, _, self.segments = _plan_pieces(
                params.pop("amplitudes"), params.pop("frequencies_hz"),
                params.pop("periods", 3), params.pop("fs_hz", None),
                params.pop("settle_periods", 2), off)
            self._pieces = pc
        elif kind == "sweep":
            self._a = _amp("amplitude", amplitude)
            fs = params.pop("fs_hz", None)
            self._f1, self._f2 = _check_sweep(frequency_hz, params.pop("f2_hz"),
                                              None if fs is None else _pos("fs_hz", fs))
            self.duration_s = _pos("duration_s", params.pop("duration_s"))
        else:  # fig18_continuous
            self._a0 = _pos("amplitude", amplitude)
            self._a1 = _pos("amplitude_end", params.pop("amplitude_end"))
            fs = params.pop("fs_hz", None)
            fsv = None if fs is None else _pos("fs_hz", fs)
            self._f1 = _freq("frequency_hz", frequency_hz, fsv)
            self._f2 = _freq("f_end_hz", params.pop("f_end_hz"), fsv)
            self.duration_s = _pos("duration_s", params.pop("duration_s"))
            self._lra = math.log(self._a1 / self._a0) / self.duration_s
        if params:
            raise ValueError(f"unknown parameters for kind {kind!r}: {sorted(params)}")
        if self._pieces is not None:
            self.duration_s = self._pieces.t_end

    def value(self, t_s: float) -> float:
        """Return the setpoint at time ``t_s`` (s, >= 0, since the start)."""
        t = float(t_s)
        if not (math.isfinite(t) and t >= 0.0):
            raise ValueError(f"t_s must be a finite time >= 0, got {t_s!r}")
        kind = self.kind
        if kind == "sine":
            return self._off - self._a * math.cos(_TWO_PI * self._f * t + self._ph)
        if kind == "triangle":
            p = self._f * t + self._ph
            return self._off + self._a * (1.0 - 4.0 * abs((p - math.floor(p)) - 0.5))
        if self.repeat and self.duration_s and t >= self.duration_s:
            t = math.fmod(t, self.duration_s)
        if self._pieces is not None:
            return self._pieces.value(t)
        T = self.duration_s
        if t > T:
            t = T  # hold the final value
        if kind == "sweep":
            return self._off - self._a * math.cos(_log_phase_scalar(t, self._f1, self._f2, T))
        env = self._a0 * math.exp(self._lra * t)
        return self._off - env * math.cos(_log_phase_scalar(t, self._f1, self._f2, T))

    def __call__(self, t_s: float) -> float:
        return self.value(t_s)
