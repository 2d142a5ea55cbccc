"""Frequency-response identification of hysteretic transducers (Sec. VIII).

* :func:`first_harmonic` -- lock-in correlation over whole periods,
* :func:`lockin_gain_phase` -- first-harmonic gain and phase of ``y`` vs ``u``,
* :func:`stepped_sine` -- gain and phase per amplitude and frequency,
* :func:`sine_sweep` -- the same from one logarithmic sweep per amplitude,
* :func:`flat_band` -- the quasistatic band where the phase stays flat
  ("hallmark of hysteresis"),
* :class:`PhaseTable`, :func:`phase_table` -- the lag ``phi(A)`` used to
  design (variable) phasers.

Phase convention: the phase of ``y`` relative to ``u`` in degrees, wrapped
to ``(-180, 180]``; negative is a lag.  Amplitudes are peak values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .checks import finite_signal, positive

__all__ = [
    "first_harmonic",
    "lockin_gain_phase",
    "FrequencyResponse",
    "stepped_sine",
    "sine_sweep",
    "flat_band",
    "PhaseTable",
    "phase_table",
]


def _window(n_samples: int, fs_hz: float, f_hz: float) -> int:
    # a window of round(k fs/f) samples counts as k whole periods
    n_periods = math.floor((n_samples + 0.5) * f_hz / fs_hz + 1e-9)
    if n_periods < 1:
        raise ValueError(
            f"signal of {n_samples} samples at fs_hz={fs_hz!r} holds less than one period "
            f"of f_hz={f_hz!r}")
    return min(n_samples, int(round(n_periods * fs_hz / f_hz)))


def first_harmonic(x, fs_hz: float, f_hz: float) -> complex:
    """First-harmonic phasor of ``x`` at ``f_hz`` over whole periods.

    Uses the first ``N`` samples, ``N`` the sample count of the largest
    whole number of periods, and fits ``x ~ c + Re(X exp(j 2 pi f t))``,
    ``t = n / fs_hz``, by least squares.  When ``N`` spans an integer number
    of periods exactly this is the plain lock-in correlation
    ``X = (2/N) sum x[n] exp(-j 2 pi f n / fs)``; the constant ``c`` keeps
    an offset from leaking into ``X`` otherwise.

    Parameters
    ----------
    x : array_like
        Samples, 1-D, finite.
    fs_hz : float
        Sampling rate (Hz).
    f_hz : float
        Analysis frequency (Hz), below Nyquist.

    Returns
    -------
    complex
        ``X``: ``abs(X)`` is the peak amplitude, ``angle(X)`` the phase (rad)
        of the cosine ``|X| cos(2 pi f t + angle X)``.

    Examples
    --------
    >>> fs = 1000.0
    >>> t = np.arange(2000) / fs
    >>> X = first_harmonic(2.0 * np.cos(2 * np.pi * 5.0 * t + 0.3), fs, 5.0)
    >>> round(abs(X), 9), round(float(np.angle(X)), 9)
    (2.0, 0.3)
    """
    fs = positive("fs_hz", fs_hz)
    f = positive("f_hz", f_hz)
    if f >= 0.5 * fs:
        raise ValueError(f"f_hz={f!r} must be below Nyquist ({0.5 * fs!r} Hz)")
    a = finite_signal("x", x)
    n = _window(a.size, fs, f)
    a = a[:n]
    ph = 2.0 * math.pi * f / fs * np.arange(n)
    c = np.cos(ph)
    s = np.sin(ph)
    m = np.column_stack([np.ones(n), c, s])
    coef, *_ = np.linalg.lstsq(m, a, rcond=None)
    return complex(coef[1], -coef[2])


def lockin_gain_phase(u, y, fs_hz: float, f_hz: float) -> tuple[float, float]:
    """First-harmonic gain and phase of ``y`` relative to ``u``.

    Parameters
    ----------
    u, y : array_like
        Input and output samples over the same instants (1-D, equal length).
    fs_hz, f_hz : float
        Sampling rate and analysis frequency (Hz).

    Returns
    -------
    gain : float
        ``|Y1| / |U1|`` (output units per input unit).
    phase_deg : float
        Phase of ``Y1 / U1`` in degrees, ``(-180, 180]``; negative = lag.
    """
    ua = finite_signal("u", u)
    ya = finite_signal("y", y)
    if ua.size != ya.size:
        raise ValueError(f"u and y must have equal lengths, got {ua.size} and {ya.size}")
    U = first_harmonic(ua, fs_hz, f_hz)
    if abs(U) == 0.0:
        raise ValueError(f"u has no first harmonic at f_hz={f_hz!r}")
    Y = first_harmonic(ya, fs_hz, f_hz)
    r = Y / U
    phase = math.degrees(math.atan2(r.imag, r.real))
    if phase == -180.0:
        phase = 180.0
    return abs(r), phase


@dataclass(frozen=True)
class FrequencyResponse:
    """Measured first-harmonic response.

    Attributes
    ----------
    amplitudes : ndarray
        Input peak amplitudes (input units), shape ``(n_amp,)``.
    frequencies_hz : ndarray
        Frequencies (Hz), shape ``(n_f,)``.
    gain : ndarray
        First-harmonic gain, shape ``(n_amp, n_f)``.
    phase_deg : ndarray
        First-harmonic phase (degrees, negative = lag), ``(n_amp, n_f)``.
    fs_hz : float
        Sampling rate of the measurement (Hz).
    offset : float
        Input offset of the test signals (input units).
    """

    amplitudes: np.ndarray
    frequencies_hz: np.ndarray
    gain: np.ndarray
    phase_deg: np.ndarray
    fs_hz: float = 0.0
    offset: float = 0.0

    @property
    def lag_deg(self) -> np.ndarray:
        """``-phase_deg``."""
        return -np.asarray(self.phase_deg)


def _grid(name: str, values) -> np.ndarray:
    a = np.atleast_1d(np.asarray(values, dtype=float))
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D sequence, got {values!r}")
    bad = ~(np.isfinite(a) & (a > 0))
    if bad.any():
        raise ValueError(f"{name} must be finite and > 0, got {a[bad][0]!r}")
    return a


def stepped_sine(
    simulate: Callable[[np.ndarray], np.ndarray],
    amplitudes: Sequence[float],
    frequencies_hz: Sequence[float],
    fs_hz: float,
    settle_periods: int = 2,
    measure_periods: int = 3,
    offset: float = 0.0,
    min_settle_s: float = 0.0,
) -> FrequencyResponse:
    """Stepped-sine identification, one fresh run per (amplitude, frequency).

    For each pair the input ``offset + A sin(2 pi f t)`` is applied for
    ``settle_periods + measure_periods`` whole periods; the settling part
    (initial curve of the hysteresis, transients) is discarded and gain and
    phase come from :func:`lockin_gain_phase` over the measured periods.

    Parameters
    ----------
    simulate : callable
        ``simulate(u) -> y`` on a *fresh* (reset) plant, e.g. a
        :class:`~phaser_ros.core.transducer.Transducer` instance.
    amplitudes : sequence of float
        Peak amplitudes (input units), > 0.
    frequencies_hz : sequence of float
        Frequencies (Hz), > 0 and below Nyquist.
    fs_hz : float
        Sampling rate of ``simulate`` (Hz).
    settle_periods, measure_periods : int
        Whole periods discarded / analysed (``>= 0`` / ``>= 1``).
    offset : float
        Constant input offset (input units).
    min_settle_s : float
        Least settling time (s): at high frequencies ``settle_periods`` is
        raised to the whole number of periods covering it, so that the
        plant's own transients (time constants, resonance ring-down) decay.

    Returns
    -------
    FrequencyResponse
    """
    fs = positive("fs_hz", fs_hz)
    amps = _grid("amplitudes", amplitudes)
    freqs = _grid("frequencies_hz", frequencies_hz)
    if np.any(freqs >= 0.5 * fs):
        raise ValueError(f"frequencies_hz must be below Nyquist ({0.5 * fs!r} Hz), "
                         f"got {freqs[freqs >= 0.5 * fs][0]!r}")
    if int(settle_periods) != settle_periods or settle_periods < 0:
        raise ValueError(f"settle_periods must be an integer >= 0, got {settle_periods!r}")
    if int(measure_periods) != measure_periods or measure_periods < 1:
        raise ValueError(f"measure_periods must be an integer >= 1, got {measure_periods!r}")
    off = float(offset)
    if not math.isfinite(off):
        raise ValueError(f"offset must be finite, got {offset!r}")
    min_settle = float(min_settle_s)
    if not (math.isfinite(min_settle) and min_settle >= 0.0):
        raise ValueError(f"min_settle_s must be finite and >= 0, got {min_settle_s!r}")
    gain = np.empty((amps.size, freqs.size))
    phase = np.empty((amps.size, freqs.size))
    for j, f in enumerate(freqs):
        n_per = max(int(settle_periods), int(math.ceil(min_settle * f - 1e-9)))
        n_settle = int(round(n_per * fs / f))
        n_meas = int(round(measure_periods * fs / f))
        t = np.arange(n_settle + n_meas) / fs
        base = np.sin(2.0 * math.pi * f * t)
        for i, a in enumerate(amps):
            u = off + a * base
            y = np.asarray(simulate(u), dtype=float)
            if y.shape != u.shape:
                raise ValueError(f"simulate returned shape {y.shape}, expected {u.shape}")
            gain[i, j], phase[i, j] = lockin_gain_phase(u[n_settle:], y[n_settle:], fs, f)
    return FrequencyResponse(amps, freqs, gain, phase, fs, off)


def sine_sweep(
    simulate: Callable[[np.ndarray], np.ndarray],
    amplitude: float | Sequence[float],
    f1_hz: float,
    f2_hz: float,
    fs_hz: float,
    cycles_per_point: int = 4,
    points_per_decade: int = 10,
    settle_periods: int = 2,
    rate_periods: float = 20.0,
    offset: float = 0.0,
) -> FrequencyResponse:
    """Identification from a slow logarithmic sine sweep.

    The sweep ``offset + A sin(theta(t))`` has instantaneous frequency
    ``f(t) = f1 (f2/f1)**(t/T)``; ``T`` is chosen so that the frequency
    changes by a factor ``e`` over ``rate_periods`` periods (slow enough to
    be quasi-stationary).  It starts with ``settle_periods`` periods at
    ``f1`` (plus half an analysis window).  At each analysis frequency ``f_k`` (log spaced,
    ``points_per_decade``) the first harmonics of ``u`` and ``y`` are
    demodulated against the sweep's own phase ``theta`` (least squares on
    ``1, cos theta, sin theta``) over ``cycles_per_point`` whole cycles of
    ``theta`` centred on the instant where ``f(t) = f_k``.

    Parameters
    ----------
    simulate : callable
        ``simulate(u) -> y`` on a fresh plant.
    amplitude : float or sequence of float
        Peak amplitude(s) (input units); one sweep each.
    f1_hz, f2_hz : float
        Sweep band (Hz), ``0 < f1 < f2 < fs/2``.
    fs_hz : float
        Sampling rate (Hz).
    cycles_per_point, points_per_decade : int
        Analysis window (cycles) and density of analysis frequencies.
    settle_periods : int
        Periods at ``f1`` before the sweep.
    rate_periods : float
        Sweep slowness (periods per e-fold of frequency).
    offset : float
        Input offset (input units).

    Returns
    -------
    FrequencyResponse
    """
    fs = positive("fs_hz", fs_hz)
    f1 = positive("f1_hz", f1_hz)
    f2 = positive("f2_hz", f2_hz)
    if not f1 < f2:
        raise ValueError(f"need f1_hz < f2_hz, got f1_hz={f1!r}, f2_hz={f2!r}")
    if f2 >= 0.5 * fs:
        raise ValueError(f"f2_hz={f2!r} must be below Nyquist ({0.5 * fs!r} Hz)")
    amps = _grid("amplitude", amplitude)
    if cycles_per_point < 1 or points_per_decade < 1 or settle_periods < 0:
        raise ValueError(
            f"need cycles_per_point >= 1, points_per_decade >= 1, settle_periods >= 0; got "
            f"{cycles_per_point!r}, {points_per_decade!r}, {settle_periods!r}")
    rate = positive("rate_periods", rate_periods)
    # f(t) = f1 exp(t / tau); periods per e-fold = integral f dt ~ f tau: choose
    # tau so that this count is >= rate_periods at the lowest frequency.
    tau = rate / f1
    dur = tau * math.log(f2 / f1)
    # settling periods plus half an analysis window at f1 before the sweep
    t_settle = (settle_periods + 0.5 * cycles_per_point) / f1
    # a little margin past f2 so the last window fits
    t_end = t_settle + dur + cycles_per_point / f2
    t = np.arange(int(math.ceil(t_end * fs)) + 1) / fs
    ts = np.clip(t - t_settle, 0.0, None)
    theta = 2.0 * math.pi * f1 * np.where(t < t_settle, t - t_settle, tau * np.expm1(ts / tau))
    n_dec = math.log10(f2 / f1)
    n_pts = max(2, int(math.floor(n_dec * points_per_decade + 1e-9)) + 1)
    freqs = f1 * (f2 / f1) ** (np.arange(n_pts) / (n_pts - 1))
    base = np.sin(theta)
    cos_t = np.cos(theta)
    sin_t = np.sin(theta)
    # analysis windows: whole cycles of the sweep's own phase, centred on f_k
    windows = []
    for f in freqs:
        tc = t_settle + tau * math.log(f / f1)
        th_c = 2.0 * math.pi * f1 * tau * math.expm1((tc - t_settle) / tau)
        lo = int(np.searchsorted(theta, th_c - math.pi * cycles_per_point))
        hi = int(np.searchsorted(theta, th_c + math.pi * cycles_per_point))
        windows.append(slice(lo, min(hi, t.size)))
    gain = np.empty((amps.size, freqs.size))
    phase = np.empty((amps.size, freqs.size))
    for i, a in enumerate(amps):
        u = offset + a * base
        y = np.asarray(simulate(u), dtype=float)
        for j, seg in enumerate(windows):
            # least squares on (1, cos theta, sin theta): offset-proof demodulation
            m = np.column_stack([np.ones(seg.stop - seg.start), cos_t[seg], sin_t[seg]])
            cu, *_ = np.linalg.lstsq(m, u[seg], rcond=None)
            cy, *_ = np.linalg.lstsq(m, y[seg], rcond=None)
            r = complex(cy[1], -cy[2]) / complex(cu[1], -cu[2])
            gain[i, j] = abs(r)
            phase[i, j] = math.degrees(math.atan2(r.imag, r.real))
    return FrequencyResponse(amps, freqs, gain, phase, fs, float(offset))


def flat_band(frequencies_hz, phase_deg, tol_deg: float = 0.3) -> tuple[float, float]:
    """Widest contiguous band where the phase stays within ``tol_deg`` of its low end.

    Among all runs ``f[i] .. f[j]`` of consecutive measurement frequencies
    with ``|phase[k] - phase[i]| <= tol_deg`` for every ``k`` in the run,
    returns the one of largest ratio ``f[j] / f[i]`` (lowest start on ties).

    Parameters
    ----------
    frequencies_hz : array_like
        Strictly increasing frequencies (Hz), > 0.
    phase_deg : array_like
        Phase at those frequencies (degrees), same length.
    tol_deg : float
        Flatness tolerance (degrees), > 0.

    Returns
    -------
    (f1, f2) : (float, float)
        Band edges (Hz); ``f1 == f2`` when no two neighbours are within tolerance.
    """
    f = _grid("frequencies_hz", frequencies_hz)
    p = finite_signal("phase_deg", np.atleast_1d(np.asarray(phase_deg, dtype=float)))
    if p.size != f.size:
        raise ValueError(f"frequencies_hz and phase_deg differ in length: {f.size} vs {p.size}")
    if np.any(np.diff(f) <= 0):
        i = int(np.flatnonzero(np.diff(f) <= 0)[0])
        raise ValueError(f"frequencies_hz must be strictly increasing, got {f[i]!r} then "
                         f"{f[i + 1]!r}")
    tol = positive("tol_deg", tol_deg)
    best = (0, 0)
    best_ratio = 1.0
    for i in range(f.size):
        j = i
        while j + 1 < f.size and abs(p[j + 1] - p[i]) <= tol:
            j += 1
        ratio = f[j] / f[i]
        if ratio > best_ratio:
            best, best_ratio = (i, j), ratio
    return float(f[best[0]]), float(f[best[1]])


@dataclass(frozen=True)
class PhaseTable:
    """Quasistatic lag versus input amplitude, ``phi(A)``.

    Attributes
    ----------
    amplitudes : tuple of float
        Peak input amplitudes (input units), strictly increasing, > 0.
    lag_deg : tuple of float
        Lag at each amplitude (degrees, positive = output lags input).

    Raises
    ------
    ValueError
        On an empty table, unequal lengths, non-finite entries, non-positive
        or non-increasing amplitudes (the message names the value).
    """

    amplitudes: tuple
    lag_deg: tuple

    def __post_init__(self) -> None:
        try:
            amps = tuple(float(a) for a in np.atleast_1d(self.amplitudes))
            lags = tuple(float(v) for v in np.atleast_1d(self.lag_deg))
        except (TypeError, ValueError):
            raise ValueError(f"PhaseTable needs numeric sequences, got amplitudes="
                             f"{self.amplitudes!r}, lag_deg={self.lag_deg!r}") from None
        if len(amps) == 0:
            raise ValueError("PhaseTable is empty: amplitudes=()")
        if len(amps) != len(lags):
            raise ValueError(f"PhaseTable lengths differ: {len(amps)} amplitudes, "
                             f"{len(lags)} lags")
        for i, a in enumerate(amps):
            if not math.isfinite(a):
                raise ValueError(f"PhaseTable amplitude {a!r} at index {i} is not finite")
            if a <= 0.0:
                raise ValueError(f"PhaseTable amplitude {a!r} at index {i} must be > 0")
        for i, v in enumerate(lags):
            if not math.isfinite(v):
                raise ValueError(f"PhaseTable lag_deg {v!r} at index {i} is not finite")
        for i in range(1, len(amps)):
            if not amps[i] > amps[i - 1]:
                raise ValueError(f"PhaseTable amplitudes must be strictly increasing: "
                                 f"{amps[i]!r} at index {i} follows {amps[i - 1]!r}")
        object.__setattr__(self, "amplitudes", amps)
        object.__setattr__(self, "lag_deg", lags)

    def __len__(self) -> int:
        return len(self.amplitudes)

    def lag_at(self, amplitude: float) -> float:
        """Linear interpolation of the lag (degrees) at ``amplitude``.

        Raises ``ValueError`` outside ``[amplitudes[0], amplitudes[-1]]``.
        """
        a = float(amplitude)
        lo, hi = self.amplitudes[0], self.amplitudes[-1]
        if not (math.isfinite(a) and lo <= a <= hi):
            raise ValueError(f"amplitude {a!r} outside the table range [{lo!r}, {hi!r}]")
        return float(np.interp(a, self.amplitudes, self.lag_deg))


def phase_table(response: FrequencyResponse, band_hz: tuple[float, float]) -> PhaseTable:
    """Lag per amplitude: minus the mean phase over the frequencies in ``band_hz``.

    Parameters
    ----------
    response : FrequencyResponse
        Measured response (e.g. from :func:`stepped_sine`).
    band_hz : (float, float)
        Quasistatic band ``(f1, f2)`` (Hz), ``f1 <= f2``; frequencies with
        ``f1 <= f <= f2`` (relative tolerance 1e-9) are averaged.

    Returns
    -------
    PhaseTable
    """
    try:
        f1, f2 = band_hz
    except (TypeError, ValueError):
        raise ValueError(f"band_hz must be (f1, f2), got {band_hz!r}") from None
    f1 = positive("band_hz[0]", f1)
    f2 = positive("band_hz[1]", f2)
    if f1 > f2:
        raise ValueError(f"band_hz needs f1 <= f2, got {band_hz!r}")
    f = np.asarray(response.frequencies_hz, dtype=float)
    sel = (f >= f1 * (1 - 1e-9)) & (f <= f2 * (1 + 1e-9))
    if not sel.any():
        raise ValueError(f"no measured frequency inside band_hz={band_hz!r} "
                         f"(measured: {f.tolist()!r})")
    ph = np.asarray(response.phase_deg, dtype=float)[:, sel]
    return PhaseTable(tuple(np.asarray(response.amplitudes, dtype=float).tolist()),
                      tuple((-ph.mean(axis=1)).tolist()))
