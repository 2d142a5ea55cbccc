"""Performance measures of hysteresis loops (Cruz-Hernández & Hayward 2001, Sec. VII).

A *loop* is the stretch of an input/output record between two consecutive
input reversals of the same kind, maximum -> minimum -> maximum.  It is split
at the input minimum into the descending path ``P_d`` (max -> min) and the
ascending path ``P_a`` (min -> max).  Two measures are computed per loop:

* the arc-length measure ``L`` (eq. 18/20), the length of the polygonal line
  through the loop's (input, output) points taken in time order, and
* the average measure ``M`` (eq. 21), the mean Euclidean distance between
  time-matched points of the ascending and descending paths.

Both are available in batch form (:func:`loop_measures`, vectorized with
numpy) and in streaming form (:class:`LoopMeasureAccumulator`, one sample per
call, plain floats) with identical results on the same samples.

Definitions used throughout (samples are indexed ``k = 0 .. N-1`` and, unless
time stamps are given, sample ``k`` is at time ``k / fs_hz``):

Reversal detection
    The input is tracked with a noise dead band ``h = dead_band >= 0`` (input
    units).  While looking for a maximum, the running maximum ``u_max`` of the
    samples since the last confirmed minimum is kept; the maximum is
    *confirmed* at the first sample ``k`` with ``u[k] < u_max - h`` (strict),
    and the turning point is the **first** sample that attained ``u_max``.
    Minima are symmetric (``u[k] > u_min + h``).  Before the first reversal
    both are tracked and whichever confirms first decides the initial
    direction; the first sample is a valid turning point (a signal starting at
    its minimum reports a minimum at index 0).  With ``h = 0`` every strict
    change of direction is a reversal.  Reversals strictly alternate.
Reversal instants
    A reversal's instant lies between samples in general.  The *top* of an
    extremum at sample ``r`` is the contiguous run of samples around it
    within the dead band of the extreme value (``x >= x[r] - h`` at a
    maximum; with ``h = 0`` the samples exactly equal to ``x[r]``: one
    sample, or a flat top of held samples), at most 64 samples on each
    side.  The instant is the vertex of the least-squares parabola through
    the top and the first sample outside it on each side: the parabola
    through three samples for a sharp extremum, the centre of a flat top,
    and a noise-averaging fit when the dead band spans many samples.
Loop
    ``(start, turn, end)`` = (index of a confirmed maximum, index of the next
    minimum, index of the next maximum), with instants ``t_start_s``,
    ``t_turn_s``, ``t_end_s``.  Every confirmed maximum except the last
    starts a loop, so consecutive loops share their boundary (sample and
    instant).  A loop is known only once its closing maximum is confirmed,
    i.e. when the input has moved back by more than ``h``; its measures read
    only the samples from 65 before ``start`` to the confirming sample, so
    the streaming accumulator reproduces the batch exactly.
``L``
    Length of the polygonal line through the loop's (input, output) samples
    in time order, from the instant ``t_start_s`` to ``t_end_s`` (the
    partial chords at both ends included pro rata; input and output units
    combined, as in the paper: scale the signals first if they differ).  The
    paper's directed distance is positive when travelling forward in time,
    so every segment counts positively.  Summing ``L`` over consecutive
    loops gives the length of the record between the first and last loop
    instants, with nothing counted twice.
``M``
    Each path is resampled at ``n = n_points`` equal fractions of its
    duration in continuous time, the signals interpolated between samples
    by local cubic (4-point Lagrange) interpolation: ascending ``a_i`` at
    fraction ``i/n`` of ``[t_turn_s, t_end_s]``, descending ``d_j`` at
    fraction ``j/n`` of ``[t_start_s, t_turn_s]``.
    ``M = (1/n) sum_{i=1}^{n} ||a_i - d_{n-i}||`` (Euclidean in the
    (input, output) plane).  The ``i = 0`` term is omitted: ``a_0`` and
    ``d_n`` are the same point (the turning instant), so it is identically
    zero.  ``a_n`` is the closing maximum and ``d_0`` the opening one; their
    distance measures how far the loop fails to close.  For input
    ``A sin(wt)`` and output ``B sin(wt - phi)`` this converges to
    ``(4/pi) B sin(phi)`` (relative error ``(pi/2n)^2/3`` from ``n``:
    8.2e-5 at ``n = 100``).
Other loop quantities
    ``amplitude`` = half the input peak-to-peak over the loop's samples
    ``start..end`` (inclusive); ``output_pp`` = output peak-to-peak over the
    same samples; ``M_normalized = M / output_pp`` (NaN when
    ``output_pp == 0``); ``period_s = t_end_s - t_start_s``; ``lag_deg`` =
    phase of the input's first harmonic minus that of the output, by lock-in
    (Fourier correlation) over the loop's ``end - start`` samples
    ``start..end-1`` taken as one period -- positive when the output lags.
Accuracy (``N`` samples per period of a smooth periodic signal)
    The parabola places a sharp reversal to ``O(N^-3)`` of the period and
    the cubic interpolation is ``O(N^-4)``, so the sampling error of ``M``
    falls with the cube of the sample spacing, wherever the reversals fall
    between samples.  On the ellipse (any grid shift, measured):
    ``|M - (4/pi) B sin(phi)| <= 0.05 B (2 pi / N)^3`` plus the ``n``
    term above -- e.g. 1.5e-3 B at ``N = 20``, 1.2e-5 B at ``N = 100`` --
    i.e. within 1 % for ``phi >= 0.2 deg`` from 100 samples per period.
    ``L`` is a chord polygon: short by ``(2 pi / N)^2 / 24`` relative
    (0.02 % at ``N = 100``).  The lag's lock-in runs over whole samples:
    error up to about ``25 deg / N`` unless a period is a whole number of
    samples.
Time stamps, held inputs, dead band
    With ``t_s`` (jittered sampling) instants, fits and interpolation use
    the stamps: an ellipse sampled with +-30 % jitter gives ``M`` to 1e-4.
    An input held over several samples (setpoints at 100 Hz into a 1 kHz
    loop) is measured as the staircase it is: its reversal instants fall in
    the centre of the held extreme, and the loop includes the hold's delay
    (about half the hold) between the underlying reference and the output
    -- at 1 Hz a 5 ms hold delay is 1.8 deg of lag, which ``M`` rightly
    counts.  An output lagging the held input by ``phi`` gives
    ``(4/pi) B sin(phi)`` to 1e-4.  With a dead band ``h`` above the input
    noise, the fit over the top averages the noise on the reversal instant;
    noise on the paths themselves still adds to ``M`` (filter input and
    output with the same filter first, :func:`filter_pair`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np

from .checks import finite_signal, sample_rate
from scipy import signal as _sig

__all__ = [
    "LoopResult",
    "LoopMeasureAccumulator",
    "arc_length",
    "average_measure",
    "find_reversals",
    "segment_loops",
    "loop_measures",
    "loops_summary",
    "first_harmonic_lag_deg",
    "filter_pair",
    "plan_summary",
]


@dataclass(frozen=True)
class LoopResult:
    """Measures of one closed input/output loop (max -> min -> max of the input).

    Attributes
    ----------
    index : int
        Loop number, 0 for the first loop of the record (or since ``reset``).
    start, end : int
        Sample indices of the opening and closing input maxima (``end`` is
        inclusive and is also the ``start`` of the next loop).
    L : float
        Arc-length measure (input and output units combined).
    M : float
        Average measure (same units).
    M_normalized : float
        ``M / output_pp``, dimensionless; NaN if ``output_pp == 0``.
    amplitude : float
        Half the input peak-to-peak over the loop, input units.
    output_pp : float
        Output peak-to-peak over the loop, output units.
    period_s : float
        Loop duration, seconds.
    lag_deg : float
        First-harmonic phase lag of the output behind the input, degrees in
        (-180, 180]; positive when the output lags.
    turn : int
        Sample index of the input minimum splitting the loop.
    t_start_s, t_turn_s, t_end_s : float
        Instants of the opening maximum, the minimum and the closing maximum,
        seconds, located between samples (see the module notes); on the
        record's time base (``k / fs_hz``, or the time stamps given).
        ``period_s = t_end_s - t_start_s``.
    """

    index: int
    start: int
    end: int
    L: float
    M: float
    M_normalized: float
    amplitude: float
    output_pp: float
    period_s: float
    lag_deg: float
    turn: int = -1
    t_start_s: float = math.nan
    t_turn_s: float = math.nan
    t_end_s: float = math.nan


# --------------------------------------------------------------------------
# validation helpers


def _check_pair(u: Any, y: Any, names=("u", "y")) -> tuple[np.ndarray, np.ndarray]:
    a = finite_signal(names[0], u)
    b = finite_signal(names[1], y)
    if a.shape != b.shape:
        raise ValueError(
            f"{names[0]} and {names[1]} must have the same length, got {a.size} and {b.size}")
    return a, b


def _check_dead_band(dead_band: Any) -> float:
    try:
        h = float(dead_band)
    except (TypeError, ValueError):
        raise ValueError(f"dead_band must be a finite number >= 0, got {dead_band!r}") from None
    if not (math.isfinite(h) and h >= 0.0):
        raise ValueError(f"dead_band must be a finite number >= 0, got {dead_band!r}")
    return h


def _check_n_points(n_points: Any) -> int:
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)):
        raise ValueError(f"n_points must be an integer >= 2, got {n_points!r}")
    if n_points < 2:
        raise ValueError(f"n_points must be an integer >= 2, got {n_points!r}")
    return int(n_points)


def _max_loop_samples(max_loop_s: Any, fs: float) -> Optional[int]:
    if max_loop_s is None:
        return None
    try:
        v = float(max_loop_s)
    except (TypeError, ValueError):
        raise ValueError(f"max_loop_s must be a positive number or None, got {max_loop_s!r}") from None
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"max_loop_s must be a positive number or None, got {max_loop_s!r}")
    return max(2, int(round(v * fs)))


def _check_times(t_s: Any, n: int) -> np.ndarray:
    t = finite_signal("t_s", t_s)
    if t.size != n:
        raise ValueError(f"t_s must have the same length as the signals ({n}), got {t.size}")
    if t.size > 1:
        dt = np.diff(t)
        if not np.all(dt > 0):
            bad = int(np.flatnonzero(~(dt > 0))[0])
            raise ValueError(
                f"t_s must be strictly increasing, got t_s[{bad + 1}]={t[bad + 1]!r} "
                f"after t_s[{bad}]={t[bad]!r}")
    return t


# --------------------------------------------------------------------------
# elementary measures


def _dist(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """sqrt(dx**2 + dy**2) (several times faster than np.hypot; no overflow
    protection, irrelevant for physical signals)."""
    return np.sqrt(dx * dx + dy * dy)


def arc_length(x: Any, y: Any) -> float:
    """Return the length of the polygonal line through the points (x[k], y[k]).

    Parameters
    ----------
    x, y : array_like, shape (N,)
        Input and output samples in time order (their own units; the length
        combines them as if they had the same unit).

    Returns
    -------
    float
        ``sum_k hypot(x[k+1]-x[k], y[k+1]-y[k])``; 0.0 for fewer than two points.

    Examples
    --------
    >>> arc_length([0.0, 3.0, 3.0], [0.0, 4.0, 0.0])
    9.0
    """
    a, b = _check_pair(x, y, ("x", "y"))
    if a.size < 2:
        return 0.0
    return float(np.sum(_dist(np.diff(a), np.diff(b))))


def _resample_uniform(v: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Linear interpolation of uniformly sampled ``v`` at fractions of its span."""
    span = v.size - 1
    pos = frac * float(span)
    k = np.minimum(np.floor(pos).astype(np.intp), span - 1)
    fr = pos - k
    return v[k] + fr * (v[k + 1] - v[k])


def average_measure(x_asc: Any, y_asc: Any, x_desc: Any, y_desc: Any,
                    n_points: int = 100) -> float:
    """Return the average measure M between an ascending and a descending path.

    Parameters
    ----------
    x_asc, y_asc : array_like, shape (Na,)
        Ascending path (input minimum -> maximum), samples equally spaced in
        time, ``Na >= 2``.
    x_desc, y_desc : array_like, shape (Nd,)
        Descending path (input maximum -> minimum), samples equally spaced in
        time, ``Nd >= 2``.
    n_points : int, optional
        Number ``n >= 2`` of equal time fractions each path is resampled at.

    Returns
    -------
    float
        ``(1/n) sum_{i=1}^{n} ||a_i - d_{n-i}||`` where ``a_i`` (``d_j``) is the
        ascending (descending) path linearly interpolated at fraction ``i/n``
        (``j/n``) of its duration.  Same units as the signals.

    Notes
    -----
    Applied to the two paths of a loop (``[turn..end]`` and ``[start..turn]``)
    this is exactly the ``M`` of :func:`loop_measures`.

    Examples
    --------
    >>> import numpy as np
    >>> th = np.linspace(0.5 * np.pi, 2.5 * np.pi, 2001)
    >>> x, y = np.sin(th), np.sin(th - np.radians(30.0))
    >>> m = average_measure(x[1000:], y[1000:], x[:1001], y[:1001])
    >>> round(float(m / (4 / np.pi * np.sin(np.radians(30.0)))), 3)
    1.0
    """
    n = _check_n_points(n_points)
    xa, ya = _check_pair(x_asc, y_asc, ("x_asc", "y_asc"))
    xd, yd = _check_pair(x_desc, y_desc, ("x_desc", "y_desc"))
    if xa.size < 2:
        raise ValueError(f"the ascending path needs >= 2 samples, got {xa.size}")
    if xd.size < 2:
        raise ValueError(f"the descending path needs >= 2 samples, got {xd.size}")
    fa = np.arange(1, n + 1) / n
    fd = np.arange(n - 1, -1, -1) / n
    dx = _resample_uniform(xa, fa) - _resample_uniform(xd, fd)
    dy = _resample_uniform(ya, fa) - _resample_uniform(yd, fd)
    return float(np.sum(_dist(dx, dy)) / n)


# --------------------------------------------------------------------------
# reversal detection and loop segmentation


def _search_py(ul: list, pos: int, mode: int, h: float):
    """Pure-Python search of the next reversal from ``pos`` (dense regime).

    Returns (turn, confirmed_at) or None when the record ends first.
    """
    n = len(ul)
    if mode == 1:
        ext = ul[pos]
        iext = pos
        for k in range(pos + 1, n):
            v = ul[k]
            if v > ext:
                ext = v
                iext = k
            elif v < ext - h:
                return iext, k
    else:
        ext = ul[pos]
        iext = pos
        for k in range(pos + 1, n):
            v = ul[k]
            if v < ext:
                ext = v
                iext = k
            elif v > ext + h:
                return iext, k
    return None


_DENSE = 48  # after a segment shorter than this, search the next one in pure Python
_CHUNK_PY = 192  # ... within this many samples (then numpy windows)


def _find_reversals(u: np.ndarray, h: float):
    """Reversal search.  Returns lists (index, kind, confirmed_at).

    ``kind`` is +1 for a maximum, -1 for a minimum.  Same state machine as
    LoopMeasureAccumulator.push, evaluated window by window with numpy
    (cost per reversal ~ a few numpy calls) or, while reversals are dense
    (noise below the dead band), sample by sample in Python.
    """
    n = u.shape[0]
    idx: list[int] = []
    kind: list[int] = []
    conf: list[int] = []
    if n < 2:
        return idx, kind, conf
    # initial phase: both directions tracked
    w = 64
    while True:
        seg = u[:w]
        down = seg < np.maximum.accumulate(seg) - h
        up = seg > np.minimum.accumulate(seg) + h
        hit = down | up
        k = int(hit.argmax())
        if hit[k]:
            break
        if w >= n:
            return idx, kind, conf
        w *= 2
    if down[k]:
        idx.append(int(seg[:k].argmax()))
        kind.append(1)
        mode = -1  # now seeking a minimum
    else:
        idx.append(int(seg[:k].argmin()))
        kind.append(-1)
        mode = 1
    conf.append(k)
    pos = k
    last = k
    maximum_acc = np.maximum.accumulate
    minimum_acc = np.minimum.accumulate
    while True:
        found = None
        if last < _DENSE:
            # dense reversals (noise above the dead band): plain Python on a short chunk
            found = _search_py(u[pos:pos + _CHUNK_PY].tolist(), 0, mode, h)
        if found is not None:
            turn, c = pos + found[0], pos + found[1]
        else:
            w = max(2 * last + 16, 2 * _CHUNK_PY)
            while True:
                end = pos + w
                seg = u[pos:end]
                if mode == 1:
                    hit = seg < maximum_acc(seg) - h
                else:
                    hit = seg > minimum_acc(seg) + h
                k = int(hit.argmax())
                if hit[k]:
                    break
                if end >= n:
                    return idx, kind, conf
                w *= 2
            turn = pos + int(seg[:k].argmax() if mode == 1 else seg[:k].argmin())
            c = pos + k
        idx.append(turn)
        kind.append(mode)
        conf.append(c)
        last = c - pos
        pos = c
        mode = -mode


def find_reversals(u: Any, dead_band: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Find the confirmed reversals (turning points) of a signal.

    Parameters
    ----------
    u : array_like, shape (N,)
        Input samples (finite).
    dead_band : float, optional
        Noise dead band ``h >= 0``, input units: a turning point is confirmed
        only once the signal has moved back by more than ``h`` from the
        running extremum (see the module notes).

    Returns
    -------
    index : ndarray of int
        Sample index of each reversal (the first sample attaining the
        extremum), increasing.
    kind : ndarray of int
        +1 for a maximum, -1 for a minimum; kinds alternate.

    Examples
    --------
    >>> find_reversals([0.0, 1.0, 3.0, 2.0, 0.5, 1.0, 0.9], dead_band=0.2)
    (array([0, 2, 4]), array([-1,  1, -1]))

    The first sample is a minimum (the signal rises from it by more than
    the dead band); the last wiggle (1.0 -> 0.9) is within the dead band.
    """
    a = finite_signal("u", u)
    idx, kind, _ = _find_reversals(a, _check_dead_band(dead_band))
    return np.asarray(idx, dtype=np.intp), np.asarray(kind, dtype=np.intp)


def _loops_from_reversals(idx, kind, conf, max_n):
    """Loops (start, turn, end, confirmed_at) from alternating reversals; optional length cut."""
    if not idx:
        return np.empty((0, 4), dtype=np.intp)
    r = np.asarray(idx, dtype=np.intp)
    c = np.asarray(conf, dtype=np.intp)
    first = 0 if kind[0] == 1 else 1
    r = r[first:]
    c = c[first:]
    m = (r.size - 1) // 2
    if m <= 0:
        return np.empty((0, 4), dtype=np.intp)
    s = r[0:2 * m:2]
    t = r[1:2 * m:2]
    e = r[2:2 * m + 1:2]
    ce = c[2:2 * m + 1:2]
    out = np.stack([s, t, e, ce], axis=1)
    if max_n is not None:
        out = out[(ce - 1 - s) < max_n]
    return out


def segment_loops(u: Any, dead_band: float = 0.0, *,
                  max_loop_s: Optional[float] = None,
                  fs_hz: Optional[float] = None) -> list[tuple[int, int, int]]:
    """Split a record into loops max -> min -> max of the input.

    Parameters
    ----------
    u : array_like, shape (N,)
        Input samples (finite).
    dead_band : float, optional
        Reversal dead band, input units (see :func:`find_reversals`).
    max_loop_s : float, optional
        Drop loops that were still open ``max_loop_s`` after their start
        (same rule as :class:`LoopMeasureAccumulator`); needs ``fs_hz``.
    fs_hz : float, optional
        Sampling rate, Hz (only used with ``max_loop_s``).

    Returns
    -------
    list of (start, turn, end)
        Sample indices of the opening maximum, the minimum and the closing
        maximum of each loop, in time order; ``end`` of one loop is the
        ``start`` of the next.

    Examples
    --------
    >>> import numpy as np
    >>> u = -np.cos(2 * np.pi * np.arange(401) / 100)   # 4 periods from a minimum
    >>> segment_loops(u)
    [(50, 100, 150), (150, 200, 250), (250, 300, 350)]
    """
    a = finite_signal("u", u)
    h = _check_dead_band(dead_band)
    max_n = None
    if max_loop_s is not None:
        if fs_hz is None:
            raise ValueError("segment_loops: max_loop_s needs fs_hz")
        max_n = _max_loop_samples(max_loop_s, sample_rate(fs_hz))
    idx, kind, conf = _find_reversals(a, h)
    loops = _loops_from_reversals(idx, kind, conf, max_n)
    return [tuple(row[:3]) for row in loops.tolist()]


# --------------------------------------------------------------------------
# continuous-time loop geometry: reversal instants between samples, paths
# interpolated in continuous time

_WINDOW = 64  # most samples on either side of an extremum its instant is fitted to
_MARGIN = _WINDOW + 1  # samples kept before a loop's opening maximum (streaming)
_OFF = np.arange(-_WINDOW - 1, _WINDOW + 2)  # fit window offsets around an extremum
_OFF_F = _OFF.astype(float)
_OFF_POW = _OFF_F[:, None] ** np.arange(5)[None, :]


def _coord(g: np.ndarray, ref: np.ndarray, t: Optional[np.ndarray]) -> np.ndarray:
    """Coordinate of samples ``g`` relative to sample ``ref``: index units when
    uniformly sampled, seconds when time-stamped."""
    if t is None:
        return (g - ref).astype(float)
    return t[g] - t[ref]


def _reversal_instants(x: np.ndarray, r: np.ndarray, c: np.ndarray, first: int,
                       ref: np.ndarray, t: Optional[np.ndarray], sign: np.ndarray,
                       h: float) -> np.ndarray:
    """Instants of the input extrema at samples ``r`` (confirmed at ``c``), between samples.

    The *top* of an extremum is the contiguous run of samples around ``r``
    within the dead band ``h`` of the extreme value (``x >= x[r] - h`` for a
    maximum, ``sign = +1``; ``x <= x[r] + h`` for a minimum, ``sign = -1``;
    one sign per reversal),
    at most ``_WINDOW`` samples on either side; the instant is the vertex of
    the least-squares parabola through the top and the first sample outside
    it on each side.  With ``h = 0`` and a single extreme sample that is the
    parabola through three samples; held samples (a flat top) give its
    centre.  Returned relative to sample ``ref`` (see :func:`_coord`); a
    reversal on the first available sample keeps its sample instant.  Only
    samples ``max(first, r - _WINDOW - 1) .. c`` are read.
    """
    r = np.asarray(r, dtype=np.intp)
    out = np.empty(r.size)
    if r.size == 0:
        return out
    xr = x[r]
    has_left = r > first
    a = np.where(has_left, r - 1, r)
    nxt = np.minimum(r + 1, c)
    thr = xr - sign * h
    # common case: both neighbours already outside the top -> three-point parabola
    simple = has_left & (sign * (x[a] - thr) < 0.0) & (sign * (x[nxt] - thr) < 0.0)
    if h == 0.0:
        simple = has_left & (x[a] != xr) & (x[nxt] != xr)
    # (ga, gc below are non-zero and of the same sign there: den != 0)
    all_simple = bool(simple.all())
    i3 = slice(None) if all_simple else np.flatnonzero(simple)
    rr, ref3 = r[i3], ref[i3]
    if rr.size:
        vb = x[rr]
        ga, gc = vb - x[rr - 1], vb - x[rr + 1]
        if t is None:  # unit spacing
            tb = (rr - ref3).astype(float)
            shift = 0.5 * (ga - gc) / (ga + gc)
            out[i3] = tb + shift
        else:
            tb = t[rr] - t[ref3]
            da, dc = t[rr] - t[rr - 1], t[rr + 1] - t[rr]
            shift = 0.5 * (dc * dc * ga - da * da * gc) / (da * gc + dc * ga)
            out[i3] = tb + np.minimum(np.maximum(shift, -da), dc)
    if all_simple:
        return out
    iw = np.flatnonzero(~simple & has_left)
    if iw.size:
        out[iw] = _window_vertex(x, r[iw], c[iw], first, ref[iw], t, sign[iw], h)
    i0 = np.flatnonzero(~has_left)
    if i0.size:
        out[i0] = _coord(r[i0], ref[i0], t)
    return out


def _window_vertex(x, r, c, first, ref, t, sign, h):
    """Vertex of the least-squares parabola through each extremum's top (vectorized).

    The window runs from the first sample outside the top on the left to the
    first outside it on the right (at most ``_WINDOW + 1`` away, never before
    ``first`` nor after the confirming sample ``c``).
    """
    off = _OFF
    g = r[:, None] + off[None, :]
    valid = (g >= first) & (g <= c[:, None])
    gv = np.minimum(np.maximum(g, first), c[:, None])
    xv = x[gv]
    xr = x[r][:, None]
    sg = sign[:, None]
    if h > 0.0:
        inside = sg * (xv - (xr - sg * h)) >= 0.0
    else:
        inside = xv == xr
    inside &= valid
    centre = _WINDOW + 1
    # nearest sample outside the top on each side (or the window's edge)
    rows = np.arange(r.size)
    left_out = ~inside[:, centre - 1::-1]
    k_left = np.argmax(left_out, axis=1)
    d_left = np.where(left_out[rows, k_left], k_left + 1, _WINDOW + 1)
    right_out = ~inside[:, centre + 1:]
    k_right = np.argmax(right_out, axis=1)
    d_right = np.where(right_out[rows, k_right], k_right + 1, _WINDOW + 1)
    lo_off = np.maximum(-d_left, first - r)
    hi_off = np.minimum(d_right, c - r)
    w = ((off >= lo_off[:, None]) & (off <= hi_off[:, None])).astype(float)
    if t is None:
        tau = _OFF_F
        pw = _OFF_POW                                       # (width, 5): 1, tau .. tau^4
        S = w @ pw                                          # (m, 5) moment sums
        B = ((xv - xr) * w) @ pw[:, :3]                     # (m, 3)
        t_lo, t_hi = tau[lo_off + centre], tau[hi_off + centre]
    else:
        tau = t[gv] - t[r][:, None]
        pw = tau[:, :, None] ** np.arange(5)[None, None, :]
        S = np.einsum("mk,mkp->mp", w, pw)
        B = np.einsum("mk,mkp->mp", (xv - xr) * w, pw[:, :, :3])
        t_lo, t_hi = tau[rows, lo_off + centre], tau[rows, hi_off + centre]
    # normal equations [[S0 S1 S2] [S1 S2 S3] [S2 S3 S4]] p = B, by Cramer's rule
    S0, S1, S2, S3, S4 = S.T
    B0, B1, B2 = B.T
    c00 = S2 * S4 - S3 * S3
    c01 = S1 * S4 - S2 * S3
    c02 = S1 * S3 - S2 * S2
    det = S0 * c00 - S1 * c01 + S2 * c02
    with np.errstate(divide="ignore", invalid="ignore"):
        p1 = (-B0 * c01 + B1 * (S0 * S4 - S2 * S2) - B2 * (S0 * S3 - S1 * S2)) / det
        p2 = (B0 * c02 - B1 * (S0 * S3 - S2 * S1) + B2 * (S0 * S2 - S1 * S1)) / det
        vertex = -p1 / (2.0 * p2)
    good = (sign * p2 < 0.0) & np.isfinite(vertex)
    vertex = np.where(good, vertex, 0.5 * (t_lo + t_hi))
    return np.minimum(np.maximum(vertex, t_lo), t_hi) + _coord(r, ref, t)


def _lagrange4(x_list, g0: np.ndarray, q: np.ndarray, ref: np.ndarray,
               t: Optional[np.ndarray]):
    """Cubic (4-point Lagrange) interpolation of each signal in ``x_list`` at
    coordinates ``q`` (relative to ``ref``), stencil ``g0 .. g0 + 3``."""
    if t is None:
        s = q - (g0 - ref[:, None])  # position in the stencil, 0..3
        w0 = -(s - 1.0) * (s - 2.0) * (s - 3.0) / 6.0
        w1 = s * (s - 2.0) * (s - 3.0) / 2.0
        w2 = -s * (s - 1.0) * (s - 3.0) / 2.0
        w3 = s * (s - 1.0) * (s - 2.0) / 6.0
    else:
        tq = q + t[ref][:, None]
        n0, n1, n2, n3 = t[g0], t[g0 + 1], t[g0 + 2], t[g0 + 3]
        d0, d1, d2, d3 = tq - n0, tq - n1, tq - n2, tq - n3
        a01, a02, a03 = n0 - n1, n0 - n2, n0 - n3
        a12, a13, a23 = n1 - n2, n1 - n3, n2 - n3
        d23 = d2 * d3
        d01 = d0 * d1
        w0 = d1 * d23 / (a01 * a02 * a03)
        w1 = d0 * d23 / (a01 * a12 * a13)
        w1 = -w1
        w2 = d01 * d3 / (a02 * a12 * a23)
        w3 = d01 * d2 / (a03 * a13 * a23)
        w3 = -w3
    return [v[g0] * w0 + v[g0 + 1] * w1 + v[g0 + 2] * w2 + v[g0 + 3] * w3 for v in x_list]


def _locate(q: np.ndarray, ref: np.ndarray, lo: np.ndarray, hi: np.ndarray,
            t: Optional[np.ndarray]) -> np.ndarray:
    """Index k of the sample interval [k, k+1] holding coordinate q (clipped to [lo, hi-1])."""
    if t is None:
        k = np.floor(q).astype(np.intp) + ref[:, None]
    else:
        tq = q + t[ref][:, None]
        k = np.searchsorted(t, tq, side="right") - 1
    return np.clip(k, lo[:, None], (hi - 1)[:, None])


def _partial_chord(x, y, r, p, ref, t):
    """Signed polygonal arc length from sample ``r`` to coordinate ``p`` (relative to ``ref``).

    Positive when ``p`` is after sample ``r``.  One chord when ``p`` lies in a
    neighbouring sample interval (the usual case, vectorized); longer walks
    (``p`` beyond a run of held samples) sample by sample.
    """
    pr = _coord(r, ref, t)
    fwd = p >= pr
    j = np.where(fwd, r + 1, r - 1)
    pj = _coord(j, ref, t)
    seg = np.sqrt((x[j] - x[r]) ** 2 + (y[j] - y[r]) ** 2)
    out = seg * (p - pr) / np.abs(pj - pr)
    far = np.flatnonzero(np.where(fwd, p > pj, p < pj))
    for i in far.tolist():
        k, pk, step = int(r[i]), float(pr[i]), 1 if fwd[i] else -1
        pi, total = float(p[i]), 0.0
        while True:
            jj = k + step
            pjj = float(_coord(np.array([jj]), ref[i:i + 1], t)[0])
            seg_i = math.sqrt((x[jj] - x[k]) ** 2 + (y[jj] - y[k]) ** 2)
            if (pjj >= pi) if step > 0 else (pjj <= pi):
                total += seg_i * (pi - pk) / (pjj - pk)
                break
            total += seg_i
            k, pk = jj, pjj
        out[i] = step * total
    return out


# --------------------------------------------------------------------------
# per-loop computations, vectorized over loops


@functools.lru_cache(maxsize=16)
def _lockin_table(n_len: int) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of one period over ``n_len`` samples (cached: loop lengths repeat)."""
    ph = (2.0 * np.pi / n_len) * np.arange(n_len)
    c, s = np.cos(ph), np.sin(ph)
    c.flags.writeable = False
    s.flags.writeable = False
    return c, s


def _measure_arrays(x, y, s, tn, e, ce, first, fs_hz, n, t=None, h=0.0, offset=0):
    """All per-loop quantities for loops (s, tn, e) (index arrays into x, y).

    ``ce`` is the sample that confirmed each closing maximum, ``first`` the
    index of the record's first sample: the computation of a loop reads
    samples ``max(first, s - _MARGIN) .. ce`` only, so the streaming
    accumulator (which holds exactly those) and the batch agree.
    """
    # One function (~95 lines) on purpose: the vectorized kernel of the batch and the
    # streaming measures, computing L, the extent, the reversal instants and M over all
    # loops at once on shared slices and reduceat boundaries; split, each piece would
    # re-slice the record (this is the 10^6-sample path of `phaser-ros bench core`).
    m = s.size
    lo = int(s[0])
    hi = int(e[-1])
    xs = x[lo:hi + 1]
    ys = y[lo:hi + 1]
    # boundaries [s0, e0, s1, e1, ...] local to xs
    b = np.empty(2 * m, dtype=np.intp)
    b[0::2] = s - lo
    b[1::2] = e - lo
    # L
    d = np.empty(xs.size, dtype=float)
    dx = d[:-1]
    np.subtract(xs[1:], xs[:-1], out=dx)
    dy = np.diff(ys)
    dx *= dx
    dy *= dy
    dx += dy
    np.sqrt(dx, out=dx)
    d[-1] = 0.0
    L = np.add.reduceat(d, b)[0::2]
    # peak-to-peak over [s, e] inclusive
    el = e - lo
    xmax = np.maximum(np.maximum.reduceat(xs, b)[0::2], xs[el])
    xmin = np.minimum(np.minimum.reduceat(xs, b)[0::2], xs[el])
    ymax = np.maximum(np.maximum.reduceat(ys, b)[0::2], ys[el])
    ymin = np.minimum(np.minimum.reduceat(ys, b)[0::2], ys[el])
    amplitude = 0.5 * (xmax - xmin)
    output_pp = ymax - ymin
    # reversal instants between samples, coordinates relative to each loop's start sample
    lo_k = np.maximum(s - _MARGIN, first)
    m3 = s.size
    sign3 = np.ones(3 * m3)
    sign3[m3:2 * m3] = -1.0
    inst = _reversal_instants(x, np.concatenate([s, tn, e]), np.concatenate([ce, ce, ce]), first,
                              np.concatenate([s, s, s]), t, sign3, h)
    ts_, tt_, te_ = inst[:m3], inst[m3:2 * m3], inst[2 * m3:]
    ok = (ts_ < tt_) & (tt_ < te_)
    if not np.all(ok):  # degenerate micro-loop: fall back to the sample instants
        ts_ = np.where(ok, ts_, 0.0)
        tt_ = np.where(ok, tt_, _coord(tn, s, t))
        te_ = np.where(ok, te_, _coord(e, s, t))
    pc = _partial_chord(x, y, np.concatenate([e, s]), np.concatenate([te_, ts_]),
                        np.concatenate([s, s]), t)
    L = L + pc[:m3] - pc[m3:]
    # M: both paths resampled at n equal fractions of continuous time (cubic interpolation)
    fa = np.arange(1, n + 1) / n
    fd = np.arange(n - 1, -1, -1) / n
    qa = tt_[:, None] + fa[None, :] * (te_ - tt_)[:, None]
    qd = ts_[:, None] + fd[None, :] * (tt_ - ts_)[:, None]
    q = np.concatenate([qa, qd])
    s2, lo2, ce2 = np.concatenate([s, s]), np.concatenate([lo_k, lo_k]), np.concatenate([ce, ce])
    g0 = np.minimum(np.maximum(_locate(q, s2, lo2, ce2, t) - 1, lo2[:, None]), (ce2 - 3)[:, None])
    xq, yq = _lagrange4((x, y), g0, q, s2, t)
    xa, ya, xd, yd = xq[:m3], yq[:m3], xq[m3:], yq[m3:]
    period = (te_ - ts_) if t is not None else (te_ - ts_) / fs_hz
    M = np.sum(_dist(xa - xd, ya - yd), axis=1) / n
    # first-harmonic lag over samples s .. e-1 (one period)
    N = e - s
    if t is None:
        # cos/sin tables once per distinct loop length, sums per loop by reduceat
        # (per-segment sums do not depend on the other loops: batch == streaming)
        tables = {n_len: _lockin_table(n_len) for n_len in np.unique(N).tolist()}
        Nl = N.tolist()
        c = np.concatenate([tables[v][0] for v in Nl])
        sn = np.concatenate([tables[v][1] for v in Nl])
        offs = np.zeros(m, dtype=np.intp)
        np.cumsum(N[:-1], out=offs[1:])
        if m == 1 or np.array_equal(e[:-1], s[1:]):
            xl = xs[:c.size]
            yl = ys[:c.size]
        else:
            g = np.arange(c.size) - np.repeat(offs, N) + np.repeat(s, N)
            xl = x[g]
            yl = y[g]
        xc = np.add.reduceat(xl * c, offs)
        xsn = np.add.reduceat(xl * sn, offs)
        yc = np.add.reduceat(yl * c, offs)
        ysn = np.add.reduceat(yl * sn, offs)
    else:
        offs = np.zeros(m, dtype=np.intp)
        np.cumsum(N[:-1], out=offs[1:])
        total = int(N.sum())
        g = np.arange(total) - np.repeat(offs, N) + np.repeat(s, N)
        ts = t[s]
        theta = (2.0 * np.pi) * (t[g] - np.repeat(ts, N)) / np.repeat(t[e] - ts, N)
        w = t[g + 1] - t[g]
        wx, wy = x[g] * w, y[g] * w
        c = np.cos(theta)
        sn = np.sin(theta)
        xc = np.add.reduceat(wx * c, offs)
        xsn = np.add.reduceat(wx * sn, offs)
        yc = np.add.reduceat(wy * c, offs)
        ysn = np.add.reduceat(wy * sn, offs)
    lag = np.degrees(np.arctan2(xc * ysn - xsn * yc, xc * yc + xsn * ysn))
    with np.errstate(divide="ignore", invalid="ignore"):
        mn = np.where(output_pp > 0.0, M / np.where(output_pp > 0.0, output_pp, 1.0), np.nan)
    if t is None:
        t0 = (s + offset) / fs_hz
        inst = (t0 + ts_ / fs_hz, t0 + tt_ / fs_hz, t0 + te_ / fs_hz)
    else:
        t0 = t[s]
        inst = (t0 + ts_, t0 + tt_, t0 + te_)
    return (L, M, mn, amplitude, output_pp, period, lag) + inst


_CHUNK = 2048  # loops per vectorized block (bounds memory of the M resampling)


def _results(loops: np.ndarray, arrays, index0: int = 0, offset: int = 0) -> list[LoopResult]:
    L, M, mn, amp, opp, per, lag, t0, t1, t2 = (np.asarray(a).tolist() for a in arrays)
    out = []
    for i, (s, tn, e) in enumerate(loops[:, :3].tolist()):
        out.append(LoopResult(index0 + i, s + offset, e + offset, L[i], M[i], mn[i],
                              amp[i], opp[i], per[i], lag[i], tn + offset, t0[i], t1[i], t2[i]))
    return out


def loop_measures(u: Any, y: Any, fs_hz: float, dead_band: float = 0.0,
                  n_points: int = 100, *, t_s: Any = None,
                  max_loop_s: Optional[float] = None) -> list[LoopResult]:
    """Compute L, M and companions for every closed loop of a record.

    Parameters
    ----------
    u : array_like, shape (N,)
        Input samples (the signal whose reversals define the loops).
    y : array_like, shape (N,)
        Output samples.
    fs_hz : float
        Sampling rate, Hz (sample ``k`` is at ``k / fs_hz`` unless ``t_s``).
    dead_band : float, optional
        Reversal dead band, input units (see module notes).
    n_points : int, optional
        Number ``n >= 2`` of equal time fractions per path for ``M``.
    t_s : array_like, shape (N,), optional
        Strictly increasing sample times, seconds (jittered records).  Paths
        are then resampled in real time and the lock-in uses these times.
    max_loop_s : float, optional
        Discard loops still open ``max_loop_s`` seconds after their start
        (counted in samples at ``fs_hz``); None keeps all.

    Returns
    -------
    list of LoopResult
        One per closed loop, in time order.

    Raises
    ------
    ValueError
        Non-finite samples, mismatched lengths, ``fs_hz <= 0``,
        ``dead_band < 0``, ``n_points < 2``.

    Notes
    -----
    Vectorized: reversals are searched window by window with numpy and all
    loops are measured together (in blocks of 2048).  10^6 samples with
    about 1000 loops take about 0.1 s (``bench/core.py``).  The cost grows
    with the number of loops: a dead band below the noise makes thousands of
    spurious micro-loops (and meaningless measures) -- set ``dead_band``
    above the input noise peak-to-peak.

    Examples
    --------
    >>> import numpy as np
    >>> fs, f, phi = 1000.0, 1.0, np.radians(20.0)
    >>> th = 2 * np.pi * f * np.arange(5001) / fs
    >>> res = loop_measures(np.sin(th), 2.0 * np.sin(th - phi), fs)
    >>> len(res), round(res[0].lag_deg, 6), round(float(res[0].M / (4 / np.pi * 2.0 * np.sin(phi))), 3)
    (4, 20.0, 1.0)
    """
    a, b = _check_pair(u, y)
    fs = sample_rate(fs_hz)
    h = _check_dead_band(dead_band)
    n = _check_n_points(n_points)
    max_n = _max_loop_samples(max_loop_s, fs)
    t = None if t_s is None else _check_times(t_s, a.size)
    idx, kind, conf = _find_reversals(a, h)
    loops = _loops_from_reversals(idx, kind, conf, max_n)
    if loops.shape[0] == 0:
        return []
    out: list[LoopResult] = []
    for c0 in range(0, loops.shape[0], _CHUNK):
        part = loops[c0:c0 + _CHUNK]
        arrays = _measure_arrays(a, b, part[:, 0], part[:, 1], part[:, 2], part[:, 3], 0,
                                 fs, n, t, h)
        out.extend(_results(part, arrays, index0=c0))
    return out


# --------------------------------------------------------------------------
# streaming


class LoopMeasureAccumulator:
    """Streaming loop segmentation and measures, one sample per call.

    Feeds the same state machine as :func:`loop_measures`; each call of
    :meth:`push` that confirms the closing maximum of a loop returns that
    loop's :class:`LoopResult`, equal (to rounding, tested to 1e-12) to the
    batch result on the same samples.  Per sample the work is a few float
    comparisons and two (three) list appends; the numpy computation runs
    once per loop closure.  Memory holds the current loop plus the samples
    pending after its last candidate reversal (while no loop is open, only
    the samples since the candidate maximum).  A loop stays open as long as
    the input does not reverse, so a stalled input grows the buffer;
    ``max_loop_s`` bounds it (the open loop is then discarded, exactly as
    ``loop_measures(..., max_loop_s=...)`` does).

    Parameters
    ----------
    fs_hz : float
        Sampling rate, Hz (sample ``k`` since reset is at ``k / fs_hz`` when
        no time stamps are pushed).
    dead_band : float, optional
        Reversal dead band, input units.
    n_points : int, optional
        Number of equal time fractions per path for ``M`` (>= 2).
    max_loop_s : float, optional
        Discard a loop still open this long after its start, seconds.

    Examples
    --------
    >>> import numpy as np
    >>> acc = LoopMeasureAccumulator(fs_hz=100.0)
    >>> u = -np.cos(2 * np.pi * np.arange(401) / 100)
    >>> out = [r for k in range(u.size) if (r := acc.push(u[k], 0.5 * u[k])) is not None]
    >>> [(r.start, r.turn, r.end) for r in out]
    [(50, 100, 150), (150, 200, 250), (250, 300, 350)]
    """

    def __init__(self, fs_hz: float, dead_band: float = 0.0, n_points: int = 100, *,
                 max_loop_s: Optional[float] = None) -> None:
        self.fs_hz = sample_rate(fs_hz)
        self.dead_band = _check_dead_band(dead_band)
        self.n_points = _check_n_points(n_points)
        self.max_loop_s = max_loop_s
        self._max_n = _max_loop_samples(max_loop_s, self.fs_hz)
        self.reset()

    def reset(self) -> None:
        """Forget all samples and loops; the next sample gets index 0."""
        self._k = 0
        self._base = 0
        self._xs: list[float] = []
        self._ys: list[float] = []
        self._ts: Optional[list[float]] = None
        self._timed: Optional[bool] = None
        self._mode = 0
        self._hi = 0.0
        self._lo = 0.0
        self._ihi = 0
        self._ilo = 0
        self._start = -1
        self._turn = -1
        self._index = 0
        self.last_result: Optional[LoopResult] = None

    @property
    def count(self) -> int:
        """Number of samples pushed since reset."""
        return self._k

    @property
    def loops_closed(self) -> int:
        """Number of loops reported since reset."""
        return self._index

    @property
    def buffered_samples(self) -> int:
        """Samples currently held (current loop + pending)."""
        return len(self._xs)

    def _trim(self, keep_from: int) -> None:
        """Drop samples before ``keep_from - _MARGIN`` (the margin: neighbours a
        loop starting at ``keep_from`` needs for its reversal instant and the
        cubic interpolation)."""
        keep_from = max(keep_from - _MARGIN, 0)
        cut = keep_from - self._base
        if cut > 0:
            del self._xs[:cut]
            del self._ys[:cut]
            if self._ts is not None:
                del self._ts[:cut]
            self._base = keep_from

    def _trim_idle(self, k: int) -> None:
        """No loop open: keep only what a loop starting at the candidate maximum needs."""
        if self._mode == -1:
            keep = k + 1  # the next loop starts after the next confirmed minimum
        else:
            keep = self._ihi
            if self._max_n is not None and k - keep >= self._max_n:
                keep = k + 1  # a loop starting there would be discarded anyway
        if keep > self._base:
            self._trim(keep)

    def _close(self, e: int, k: int) -> LoopResult:
        """Measure the loop closing at maximum ``e``, confirmed by sample ``k``."""
        s, tn, base = self._start, self._turn, self._base
        stop = k - base + 1
        x = np.array(self._xs[:stop])
        y = np.array(self._ys[:stop])
        t = None if self._ts is None else np.array(self._ts[:stop])
        loops = np.array([[s - base, tn - base, e - base]], dtype=np.intp)
        arrays = _measure_arrays(x, y, loops[:, 0], loops[:, 1], loops[:, 2],
                                 np.array([k - base]), -base, self.fs_hz, self.n_points, t,
                                 self.dead_band, base)
        res = _results(loops, arrays, self._index, base)[0]
        self._index += 1
        self.last_result = res
        return res

    def push(self, x: float, y: float, t: Optional[float] = None) -> Optional[LoopResult]:
        """Add one (input, output) sample; return a LoopResult if a loop closed.

        Parameters
        ----------
        x, y : float
            Input and output sample (finite).
        t : float, optional
            Sample time, seconds, strictly increasing.  Either always or never
            given since the last reset.

        Returns
        -------
        LoopResult or None
        """
        x = float(x)
        y = float(y)
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"push: non-finite sample x={x!r}, y={y!r} at index {self._k}")
        k = self._k
        if t is not None or self._timed:
            self._push_time(t, k)
        elif self._timed is None:
            self._timed = False
        self._xs.append(x)
        self._ys.append(y)
        self._k = k + 1
        h = self.dead_band
        mode = self._mode
        result = None
        if mode == 1:  # seeking a maximum
            if x > self._hi:
                self._hi = x
                self._ihi = k
            elif x < self._hi - h:
                result = self._confirm_max(k, x)
        elif mode == -1:  # seeking a minimum
            if x < self._lo:
                self._lo = x
                self._ilo = k
            elif x > self._lo + h:
                self._confirm_min(k, x)
        else:
            if k == 0:
                self._hi = self._lo = x
            if x > self._hi:
                self._hi = x
                self._ihi = k
            if x < self._lo:
                self._lo = x
                self._ilo = k
            if x < self._hi - h:
                self._confirm_max(k, x)
            elif x > self._lo + h:
                self._confirm_min(k, x)
        if self._start >= 0:
            if self._max_n is not None and k - self._start >= self._max_n:
                self._start = -1
                self._turn = -1
                self._trim_idle(k)
        else:
            self._trim_idle(k)
        return result

    def _push_time(self, t: Optional[float], k: int) -> None:
        if t is None:
            raise ValueError(f"push: time stamps were given before; t is missing at index {k}")
        if self._timed is False:
            raise ValueError(f"push: t given at index {k} but not for earlier samples")
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"push: non-finite time t={t!r} at index {k}")
        if self._timed is None:
            self._timed = True
            self._ts = []
        elif self._ts and not t > self._last_t:
            raise ValueError(f"push: t={t!r} is not after the previous time {self._last_t!r}")
        self._last_t = t
        self._ts.append(t)

    def _confirm_max(self, k: int, x: float) -> Optional[LoopResult]:
        e = self._ihi
        result = None
        if self._start >= 0 and self._turn >= 0:
            result = self._close(e, k)
        self._start = e
        self._turn = -1
        self._trim(e)
        self._mode = -1
        self._lo = x
        self._ilo = k
        return result

    def _confirm_min(self, k: int, x: float) -> None:
        if self._start >= 0:
            self._turn = self._ilo
        else:
            self._trim(k)
        self._mode = 1
        self._hi = x
        self._ihi = k


# --------------------------------------------------------------------------
# lag, filtering, plan summary


def _lag_from_sums(x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> float:
    c = np.cos(theta)
    s = np.sin(theta)
    xc, xs, yc, ys = x @ c, x @ s, y @ c, y @ s
    return float(np.degrees(np.arctan2(xc * ys - xs * yc, xc * yc + xs * ys)))


def first_harmonic_lag_deg(u: Any, y: Any, fs_hz: float, f_hz: Optional[float] = None, *,
                           dead_band: float = 0.0) -> float:
    """Return the first-harmonic phase lag of ``y`` behind ``u``, degrees.

    Parameters
    ----------
    u, y : array_like, shape (N,)
        Input and output samples.
    fs_hz : float
        Sampling rate, Hz.
    f_hz : float, optional
        Fundamental frequency, Hz.  The lock-in then runs over the largest
        whole number of periods from the first sample.  If None, the record
        is segmented into loops (:func:`segment_loops`) and the lock-in runs
        over the whole loops, with as many cycles as loops.
    dead_band : float, optional
        Reversal dead band used when ``f_hz`` is None, input units.

    Returns
    -------
    float
        ``arg(U) - arg(Y)`` of the first-harmonic phasors, wrapped to
        (-180, 180]; positive when the output lags.

    Raises
    ------
    ValueError
        Fewer than one whole period (or no loop), bad samples or rates.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(3000) / 1000.0
    >>> round(first_harmonic_lag_deg(np.sin(2*np.pi*t), np.sin(2*np.pi*t - 0.5), 1000.0, 1.0), 4)
    28.6479
    """
    a, b = _check_pair(u, y)
    fs = sample_rate(fs_hz)
    if f_hz is not None:
        f = float(f_hz)
        if not (math.isfinite(f) and 0.0 < f < fs / 2.0):
            raise ValueError(f"f_hz must be in (0, fs_hz/2) = (0, {fs / 2.0}), got {f_hz!r}")
        per = fs / f
        nper = math.floor(a.size / per + 1e-9)
        if nper < 1:
            raise ValueError(
                f"record of {a.size} samples is shorter than one period at f_hz={f_hz!r}")
        ns = min(a.size, int(round(nper * per)))
        theta = (2.0 * np.pi * f / fs) * np.arange(ns)
        return _lag_from_sums(a[:ns], b[:ns], theta)
    loops = segment_loops(a, dead_band)
    if not loops:
        raise ValueError("first_harmonic_lag_deg: no closed loop in the input; give f_hz")
    s0, e1 = loops[0][0], loops[-1][2]
    ns = e1 - s0
    theta = (2.0 * np.pi * len(loops) / ns) * np.arange(ns)
    return _lag_from_sums(a[s0:e1], b[s0:e1], theta)


def filter_pair(x: Any, y: Any, sos: Any, *, zero_phase: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    """Filter input and output with the same filter before measuring.

    Noise inflates the arc length ``L``; filtering both signals with the same
    filter shifts them by the same phase and so preserves the input-output
    phase relationship (paper, Sec. VII-A).

    Parameters
    ----------
    x, y : array_like, shape (N,)
        Input and output samples.
    sos : array_like, shape (n_sections, 6)
        Second-order sections, e.g. ``scipy.signal.butter(..., output='sos', fs=fs_hz)``.
    zero_phase : bool, optional
        If True use forward-backward filtering (``sosfiltfilt``, no delay);
        otherwise causal ``sosfilt`` started in steady state at the first
        sample (no start-up transient).

    Returns
    -------
    xf, yf : ndarray
        Filtered input and output.

    Examples
    --------
    >>> import numpy as np
    >>> from scipy.signal import butter
    >>> sos = butter(2, 50.0, fs=1000.0, output="sos")
    >>> xf, yf = filter_pair(np.ones(10), 2 * np.ones(10), sos)
    >>> bool(np.allclose(xf, 1.0) and np.allclose(yf, 2.0))
    True
    """
    a, b = _check_pair(x, y, ("x", "y"))
    s = np.asarray(sos, dtype=float)
    if s.ndim != 2 or s.shape[1] != 6 or s.shape[0] < 1:
        raise ValueError(f"sos must have shape (n_sections, 6), got {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("sos contains non-finite coefficients")
    if a.size == 0:
        return a.copy(), b.copy()
    if zero_phase:
        return _sig.sosfiltfilt(s, a), _sig.sosfiltfilt(s, b)
    zi = _sig.sosfilt_zi(s)
    xf, _ = _sig.sosfilt(s, a, zi=zi * a[0])
    yf, _ = _sig.sosfilt(s, b, zi=zi * b[0])
    return xf, yf


def _flatten(values: Any, out: list) -> None:
    if isinstance(values, Mapping):
        for v in values.values():
            _flatten(v, out)
    elif isinstance(values, (list, tuple)) and any(isinstance(v, Mapping) for v in values):
        for v in values:
            _flatten(v, out)
    else:
        arr = np.asarray(values, dtype=float)
        out.extend(arr.ravel().tolist())


def loops_summary(r: Any, y: Any, fs_hz: float,
                  keep: Optional[Callable[[LoopResult], bool]] = None) -> dict[str, float]:
    """Mean loop measures of one record and its largest tracking error (one test-plan cell).

    Parameters
    ----------
    r, y : array_like, shape (N,)
        Reference (whose reversals define the loops) and output, same units.
    fs_hz : float
        Sampling rate, Hz.
    keep : callable, optional
        ``keep(loop) -> bool`` selects the loops counted (e.g. those starting
        after the first whole period); default every loop.

    Returns
    -------
    dict
        ``M``, ``M_normalized``, ``L``: the means over the kept loops of
        :func:`loop_measures`' ``M``, ``M_normalized`` and ``L``;
        ``max_error``: the largest ``|r - y|`` over their samples (output
        units); ``loops``: how many were kept (0: every measure NaN).

    Examples
    --------
    >>> import numpy as np
    >>> fs = 1000.0
    >>> t = np.arange(5000) / fs
    >>> r = np.cos(2 * np.pi * t)
    >>> s = loops_summary(r, 0.9 * r, fs)
    >>> s["loops"], round(s["M"], 6), round(s["max_error"], 3)
    (4, 0.0, 0.1)
    """
    r = np.asarray(r, dtype=float)
    y = np.asarray(y, dtype=float)
    loops = [lp for lp in loop_measures(r, y, fs_hz) if keep is None or keep(lp)]
    if not loops:
        return dict(M=math.nan, M_normalized=math.nan, L=math.nan, max_error=math.nan, loops=0)
    err = max(float(np.max(np.abs(r[lp.start:lp.end + 1] - y[lp.start:lp.end + 1])))
              for lp in loops)
    return dict(M=float(np.mean([lp.M for lp in loops])),
                M_normalized=float(np.mean([lp.M_normalized for lp in loops])),
                L=float(np.mean([lp.L for lp in loops])), max_error=err, loops=len(loops))


def plan_summary(values: Any) -> float:
    """Return the mean of a measure over a test plan (paper eq. 22).

    ``(1 / (p q)) sum_i sum_j M(f_i, A_j)`` over frequencies ``f_1..f_p`` and
    amplitudes ``A_1..A_q``.

    Parameters
    ----------
    values : array_like or Mapping
        The measure (M, L, ...) per plan cell: a 2-D array
        (amplitudes x frequencies, or a 1-D row for a single amplitude), or a
        mapping ``{(A, f): value}`` / nested ``{A: {f: value}}``.  Each value
        is typically the mean of the measure over the loops of that cell.

    Returns
    -------
    float

    Raises
    ------
    ValueError
        Empty plan, a NaN/inf cell, or an array of more than two dimensions.

    Examples
    --------
    >>> plan_summary([[1.0, 2.0], [3.0, 4.0]])
    2.5
    >>> plan_summary({(1.0, 0.5): 0.2, (1.0, 1.0): 0.4})
    0.30000000000000004
    """
    if isinstance(values, Mapping):
        flat: list = []
        _flatten(values, flat)
        arr = np.asarray(flat, dtype=float)
    else:
        arr = np.asarray(values, dtype=float)
        if arr.ndim > 2:
            raise ValueError(f"plan_summary expects a 1-D or 2-D grid, got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError("plan_summary: empty test plan")
    if not np.all(np.isfinite(arr)):
        flat_arr = arr.ravel()
        bad = int(np.flatnonzero(~np.isfinite(flat_arr))[0])
        raise ValueError(f"plan_summary: non-finite value {flat_arr[bad]!r} in cell {bad}")
    return float(arr.mean())
