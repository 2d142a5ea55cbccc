"""Phasers: unit-gain operators that shift a periodic signal by a fixed angle.

The ideal phaser of Cruz-Hernández & Hayward (2001, Sec. V) has frequency
response ``exp(+j*theta)`` for positive and ``exp(-j*theta)`` for negative
frequencies.  In the time domain::

    y = cos(theta) * u - sin(theta) * H{u}

where ``H`` is the standard Hilbert transform (``H{cos} = sin``).  The paper
writes ``y = cos(theta) u + sin(theta) Ĥ{u}``; here ``Ĥ = -H`` so that a
**positive angle is a lead**: ``u = cos(w t)`` gives ``y = cos(w t + theta)``.
Negative angles (lags) are allowed; ``|angle_deg| < 90`` is required by every
phaser.

Four implementations (Sec. VI of the paper):

* :class:`IdealPhaser` -- non-causal, exact, by FFT (analytic-signal rotation);
  the offline reference.  Also with a per-sample angle.
* :class:`HilbertPhaser` -- odd-length linear-phase FIR Hilbert transformer,
  direct path delayed by ``(N-1)/2`` samples so the branches align; the
  whole output is delayed by ``delay_s = (N-1)/2/fs``.
* :class:`PDPhaser` -- ``y = cos(theta) u + (sin(theta)/w0) du/dt`` for one
  frequency ``f0``, with a two-tap discrete form that is exact at ``f0``.
* :class:`LeadPhaser` -- ``C(s) = k prod (s + z_i)/(s + p_i)``, the
  band-limited fractional-order ``s**(theta/90)`` (Oustaloup placement,
  optional least-squares refinement, :func:`design_lead`), pre-warped Tustin,
  run as second-order sections.

Every causal phaser has ``step(x) -> y`` (plain Python floats, for a 1 kHz
loop), ``filter(x)`` (same result as stepping, continues the same state),
``reset(x0)`` (steady state for a constant input ``x0``),
``frequency_response(f_hz)`` of the discrete implementation that actually runs
and ``analog_response(f_hz)`` of its continuous prototype.

Units: frequencies in Hz, sampling rate ``fs_hz`` in Hz, angles in degrees,
analog zeros/poles in rad/s, delays in seconds.
"""

from __future__ import annotations

import functools
import math
from operator import mul
from typing import Tuple

import numpy as np

from .checks import finite, finite_signal, sample_rate
from scipy import optimize, signal

__all__ = [
    "Phaser",
    "IdealPhaser",
    "HilbertPhaser",
    "PDPhaser",
    "LeadPhaser",
    "design_lead",
    "placement_extension",
    "LEAD_TOLERANCE_DEG_PER_DEG",
]

# ---------------------------------------------------------------------------
# Documented tolerances of the lead design (analog prototype).  Key:
# (order, decades of the band f2/f1); value: (Oustaloup, refined) worst phase
# error over the band divided by |angle|, maximum over the angles
# 5, 10, 20, 30, 38, 45, 60, 70, 80, 85, 89, -5, -40, -85 deg on 1500 log-spaced points,
# rounded up to 2 significant digits.  Multiply by |angle_deg| for a bound in
# degrees.  Checked by tests/test_phasers.py::test_lead_tolerance_table.
# ---------------------------------------------------------------------------
LEAD_TOLERANCE_DEG_PER_DEG = {
    # (order, decades): (oustaloup, refined)
    (1, 1): (0.39, 0.33),
    (2, 1): (0.17, 0.032),
    (3, 1): (0.12, 0.0026),
    (4, 1): (0.07, 0.00034),
    (6, 1): (0.07, 0.00034),
    (8, 1): (0.07, 0.00037),
    (2, 2): (0.24, 0.23),
    (3, 2): (0.16, 0.052),
    (4, 2): (0.11, 0.011),
    (6, 2): (0.064, 0.00044),
    (8, 2): (0.065, 0.00034),
    (3, 3): (0.22, 0.19),
    (4, 3): (0.16, 0.064),
    (6, 3): (0.064, 0.0067),
    (8, 3): (0.064, 0.00065),
}


# ---------------------------------------------------------------------------
# validation helpers (shared with variable_phaser)
# ---------------------------------------------------------------------------
def _check_angle(angle_deg) -> float:
    try:
        a = float(angle_deg)
    except (TypeError, ValueError):
        raise ValueError(f"angle_deg must be a real number, got {angle_deg!r}") from None
    if not math.isfinite(a) or abs(a) >= 90.0:
        raise ValueError(f"angle_deg must be finite with |angle_deg| < 90, got {angle_deg!r}")
    return a


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
        if isinstance(order, float) and order.is_integer():
            order = int(order)
        else:
            raise ValueError(f"order must be an integer >= 1, got {order!r}")
    if order < 1:
        raise ValueError(f"order must be an integer >= 1, got {order!r}")
    return int(order)


def _check_band(band_hz, fs_hz=None) -> Tuple[float, float]:
    try:
        f1, f2 = (float(v) for v in band_hz)
    except (TypeError, ValueError):
        raise ValueError(f"band_hz must be a pair (f1, f2) in Hz, got {band_hz!r}") from None
    if not (math.isfinite(f1) and math.isfinite(f2)):
        raise ValueError(f"band_hz must be finite, got {band_hz!r}")
    if f1 <= 0.0:
        raise ValueError(f"band_hz lower edge f1 must be > 0 Hz, got f1={f1!r}")
    if f1 >= f2:
        raise ValueError(f"band_hz needs f1 < f2, got f1={f1!r} >= f2={f2!r}")
    if fs_hz is not None and f2 >= 0.5 * fs_hz:
        raise ValueError(
            f"band_hz upper edge f2={f2!r} Hz must be below the Nyquist frequency "
            f"fs_hz/2={0.5 * fs_hz!r} Hz"
        )
    return f1, f2


def _freq_array(f_hz) -> np.ndarray:
    f = np.atleast_1d(np.asarray(f_hz, dtype=float))
    if not np.all(np.isfinite(f)):
        raise ValueError(f"f_hz must be finite, got {f_hz!r}")
    return f


# ---------------------------------------------------------------------------
# base class
# ---------------------------------------------------------------------------
class Phaser:
    """Common interface of the phasers (positive ``angle_deg`` = lead).

    Attributes
    ----------
    angle_deg : float
        Phase shift provided (deg); positive is a lead.
    fs_hz : float or None
        Sampling rate (Hz) of the streaming implementation.
    delay_s : float
        Pure delay (s) of the streaming implementation relative to the ideal
        phaser (non-zero only for :class:`HilbertPhaser`).
    """

    angle_deg: float
    fs_hz: float | None
    delay_s: float = 0.0

    def step(self, x: float) -> float:  # pragma: no cover - interface
        """Process one sample (plain float in, plain float out)."""
        raise NotImplementedError

    def filter(self, x) -> np.ndarray:  # pragma: no cover - interface
        """Process an array; same result as calling :meth:`step` on each sample."""
        raise NotImplementedError

    def reset(self, x0: float = 0.0) -> None:  # pragma: no cover - interface
        """Set the state to the steady state for the constant input ``x0``."""
        raise NotImplementedError

    def frequency_response(self, f_hz) -> np.ndarray:  # pragma: no cover - interface
        """Complex response of the streaming (discrete) implementation at ``f_hz`` (Hz)."""
        raise NotImplementedError

    def analog_response(self, f_hz) -> np.ndarray:  # pragma: no cover - interface
        """Complex response of the continuous prototype at ``f_hz`` (Hz)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(angle_deg={self.angle_deg!r}, fs_hz={self.fs_hz!r})"


# ---------------------------------------------------------------------------
# ideal (non-causal) phaser
# ---------------------------------------------------------------------------
def _analytic(x: np.ndarray) -> np.ndarray:
    return signal.hilbert(x)


class IdealPhaser(Phaser):
    """Ideal, non-causal phaser applied offline by FFT.

    ``y = Re(exp(j*theta) * (x + j*H{x}))`` where ``x + j*H{x}`` is the
    analytic signal (:func:`scipy.signal.hilbert`); i.e. every positive
    frequency bin is rotated by ``exp(+j*theta)``.  The DC and Nyquist bins
    have no Hilbert component and are scaled by ``cos(theta)``.  The FFT treats
    ``x`` as one period of a periodic signal: a sine with a whole number of
    periods in the record is shifted exactly.

    Parameters
    ----------
    angle_deg : float
        Phase shift (deg), positive = lead, ``|angle_deg| < 90``.
    fs_hz : float, optional
        Sampling rate (Hz); only informative (the phase shift is independent
        of frequency).

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(1000) / 1000.0
    >>> y = IdealPhaser(30.0).apply(np.sin(2 * np.pi * 5 * t))
    >>> bool(np.allclose(y, np.sin(2 * np.pi * 5 * t + np.radians(30.0))))
    True
    """

    delay_s = 0.0

    def __init__(self, angle_deg: float, fs_hz: float | None = None):
        self.angle_deg = _check_angle(angle_deg)
        self.fs_hz = None if fs_hz is None else sample_rate(fs_hz)

    def apply(self, x) -> np.ndarray:
        """Shift the whole record ``x`` by ``angle_deg`` (non-causal, FFT).

        Parameters
        ----------
        x : array_like, shape (n,)
            Finite samples.

        Returns
        -------
        y : ndarray, shape (n,)
        """
        x = finite_signal("signal", x)
        if x.size == 0:
            return x.copy()
        th = math.radians(self.angle_deg)
        return np.real(np.exp(1j * th) * _analytic(x))

    def apply_variable(self, x, angle_deg) -> np.ndarray:
        """Variable ideal phaser: rotate the analytic signal by a per-sample angle.

        ``y[n] = Re(exp(j*theta[n]) * (x + j*H{x})[n])``; for a constant angle
        this equals :meth:`apply`.  Serves as the non-causal reference of the
        variable phaser.

        Parameters
        ----------
        x : array_like, shape (n,)
        angle_deg : array_like, shape (n,) or scalar
            Angle (deg) per sample, each ``|angle| < 90``.
        """
        x = finite_signal("signal", x)
        ang = np.broadcast_to(np.asarray(angle_deg, dtype=float), x.shape)
        bad = ~np.isfinite(ang) | (np.abs(ang) >= 90.0)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"angle_deg must be finite with |angle_deg| < 90, got {ang[i]!r} at index {i}"
            )
        if x.size == 0:
            return x.copy()
        return np.real(np.exp(1j * np.radians(ang)) * _analytic(x))

    def filter(self, x) -> np.ndarray:
        """Same as :meth:`apply` (offline; the ideal phaser cannot stream)."""
        return self.apply(x)

    def step(self, x: float) -> float:
        """Not available: the ideal phaser is non-causal."""
        raise NotImplementedError(
            "IdealPhaser is non-causal and cannot be stepped; use HilbertPhaser, "
            "PDPhaser or LeadPhaser online, IdealPhaser.apply offline"
        )

    def reset(self, x0: float = 0.0) -> None:
        """No state; present for interface symmetry."""
        finite("sample", x0)

    def frequency_response(self, f_hz) -> np.ndarray:
        """``exp(j*theta*sign(f))`` (``cos(theta)`` at ``f = 0``)."""
        f = _freq_array(f_hz)
        th = math.radians(self.angle_deg)
        return np.where(f == 0.0, math.cos(th), np.exp(1j * th * np.sign(f)))

    analog_response = frequency_response


# ---------------------------------------------------------------------------
# FIR Hilbert phaser
# ---------------------------------------------------------------------------
def _hilbert_taps_window(numtaps: int, window) -> np.ndarray:
    """Windowed ideal Hilbert transformer taps approximating ``-j*sign(w)`` (delayed)."""
    d = (numtaps - 1) // 2
    k = np.arange(numtaps) - d
    h = np.zeros(numtaps)
    odd = (k % 2) != 0
    h[odd] = 2.0 / (np.pi * k[odd])
    return h * signal.get_window(window, numtaps, fftbins=False)


class HilbertPhaser(Phaser):
    """FIR phaser: delayed direct path plus an FIR Hilbert transformer (Sec. VI-A).

    ``y[n] = cos(theta) x[n-D] - sin(theta) (h_H * x)[n]``, with ``h_H`` an
    odd-length (type III, antisymmetric) Hilbert transformer of ``N`` taps and
    ``D = (N-1)/2``.  Relative to the ideal phaser the output is delayed by
    exactly ``delay_s = D/fs_hz`` seconds (linear phase); after removing that
    delay the response is ``cos(theta) + j sin(theta) A(f)`` with ``A`` the
    real amplitude of the transformer, so the phase error is
    ``atan(tan(theta) A(f)) - theta`` ~ ``(A-1) sin(2 theta)/2`` rad: it
    vanishes where ``A = 1`` and is worst at 45 deg.

    Parameters
    ----------
    angle_deg : float
        Phase lead (deg), ``|angle_deg| < 90``.
    fs_hz : float
        Sampling rate (Hz).
    numtaps : int, optional
        Odd number of taps ``N``.  Default: 31 without ``band_hz``; with
        ``band_hz`` the smallest ``N`` (windowed design, ``N = 3 mod 4``)
        that meets ``tol_deg`` over the band.
    band_hz : (float, float), optional
        Band (Hz) over which the phase error must be below ``tol_deg``
        (``0 < f1 < f2 < fs/2``).  If given with an explicit ``numtaps`` that
        cannot meet it, ``ValueError`` reports the achieved error.
    window : str or tuple, optional
        Window for the windowed-ideal design (:func:`scipy.signal.get_window`),
        default ``('kaiser', 6.0)``.  Ignored for ``method='remez'``.
    method : {'window', 'remez'}
        ``'remez'`` designs an equiripple transformer over ``band_hz``
        (:func:`scipy.signal.remez`, ``type='hilbert'``) and needs ``numtaps``
        and ``band_hz``.
    tol_deg : float
        Phase tolerance (deg) for ``band_hz`` and for :attr:`band_hz` when no
        band is given (default 1 deg).

    Attributes
    ----------
    taps : ndarray
        The ``N`` taps of the complete phaser FIR (direct + Hilbert branch).
    delay_s : float
        ``(N-1)/2/fs_hz``.
    band_hz : (float, float)
        Widest band around ``fs/4`` where the phase error (delay removed) is
        below ``tol_deg`` *for this angle*; for ``angle_deg = 0`` it is the
        whole open interval ``(0, fs/2)``.

    Notes
    -----
    The transformer's amplitude goes to zero at DC and at Nyquist, so the
    phase goes to 0 there.  For the windowed design the usable band is
    symmetric about ``fs/4``: ``[f_lo, fs/2 - f_lo]``.  Measured with the
    default Kaiser(6) window, worst angle (45 deg), the band where the phase
    error is < 1 deg (and < 0.1 deg) starts at (``f_lo / fs``):

    ====== ================= =================
    N      error < 1 deg     error < 0.1 deg
    ====== ================= =================
    15     0.109             0.133
    31     0.0507            0.0620
    63     0.0246            0.0300
    127    0.0121            0.0148
    255    0.00599           0.00732
    1023   0.00150           0.00183
    ====== ================= =================

    i.e. ``f_lo ~ 1.55 fs/N`` (1 deg; 1.63 at N = 15), ``1.9 fs/N`` (0.1 deg).  A low band
    needs ``N`` of order ``1.55 fs / f1`` and adds a delay of ``N/(2 fs)``
    ~ ``0.8/f1`` s: the FIR form suits a small band around a known
    samples-per-cycle ratio (e.g. 4..20 samples per cycle), as the
    paper says.  The streaming cost is one dot product of ``N`` floats.
    """

    def __init__(
        self,
        angle_deg: float,
        fs_hz: float,
        numtaps: int | None = None,
        band_hz: Tuple[float, float] | None = None,
        window=("kaiser", 6.0),
        method: str = "window",
        tol_deg: float = 1.0,
    ):
        self.angle_deg = _check_angle(angle_deg)
        self.fs_hz = sample_rate(fs_hz)
        tol_deg = float(tol_deg)
        if not math.isfinite(tol_deg) or tol_deg <= 0.0:
            raise ValueError(f"tol_deg must be finite and > 0, got {tol_deg!r}")
        self.tol_deg = tol_deg
        if method not in ("window", "remez"):
            raise ValueError(f"method must be 'window' or 'remez', got {method!r}")
        self.method = method
        self.window = window
        band = None if band_hz is None else _check_band(band_hz, self.fs_hz)
        if numtaps is not None:
            if isinstance(numtaps, bool) or int(numtaps) != numtaps or numtaps < 3 or numtaps % 2 == 0:
                raise ValueError(f"numtaps must be an odd integer >= 3, got {numtaps!r}")
            numtaps = int(numtaps)
        if method == "remez":
            if band is None or numtaps is None:
                raise ValueError("method='remez' needs both numtaps and band_hz")
            self.hilbert_taps = signal.remez(numtaps, list(band), [1.0], type="hilbert", fs=self.fs_hz)
            # remez returns the +j*sign convention? normalize to -j*sign (standard H)
            self.hilbert_taps = self._standard_sign(self.hilbert_taps)
        else:
            if numtaps is None:
                numtaps = 31 if band is None else self._size_for_band(band, window, tol_deg)
            self.hilbert_taps = _hilbert_taps_window(numtaps, window)
        self.numtaps = numtaps
        d = (numtaps - 1) // 2
        self._d = d
        th = math.radians(self.angle_deg)
        taps = -math.sin(th) * self.hilbert_taps
        taps[d] += math.cos(th)
        self.taps = taps
        self.delay_s = d / self.fs_hz
        if band is not None:
            err = self.max_phase_error_deg(band)
            if err > tol_deg:
                raise ValueError(
                    f"numtaps={numtaps} gives a phase error of {err:.3g} deg > tol_deg={tol_deg!r} "
                    f"over band_hz={band!r}; increase numtaps or leave it None"
                )
            self.band_hz = band
        else:
            self.band_hz = self.phase_error_band_hz(tol_deg)
        # streaming state: doubled ring buffer so the last N samples are a slice
        self._taps_rev = [float(v) for v in taps[::-1]]
        # windowed designs have exact zeros at even offsets from the centre:
        # then only the odd-offset taps (every other one) and the centre tap
        # are used, halving the per-sample cost
        k = np.arange(numtaps) - d
        even_off = (k % 2 == 0) & (k != 0)
        self._sparse = bool(np.all(self.hilbert_taps[even_off] == 0.0))
        rev = taps[::-1]
        self._start = 0 if d % 2 == 1 else 1  # first odd-offset index (oldest first)
        self._taps_odd = [float(v) for v in rev[self._start::2]]
        self._centre = float(taps[d])
        self._buf = [0.0] * (2 * numtaps)
        self._pos = 0

    # -- design helpers -----------------------------------------------------
    def _standard_sign(self, h: np.ndarray) -> np.ndarray:
        # response at fs/4 of the standard Hilbert transformer (delay removed) is -j
        w = 0.5 * np.pi
        n = np.arange(h.size) - (h.size - 1) // 2
        val = np.sum(h * np.exp(-1j * w * n))
        return h if val.imag < 0 else -h

    def _size_for_band(self, band, window, tol_deg) -> int:
        th = math.radians(45.0)
        def ok(n):
            h = _hilbert_taps_window(n, window)
            return _hilbert_phase_error(h, band, self.fs_hz, th) <= tol_deg
        f_edge = min(band[0], 0.5 * self.fs_hz - band[1])
        n = max(7, int(1.2 * self.fs_hz / f_edge))
        n += (3 - n % 4) % 4  # N = 3 mod 4: the end taps are non-zero
        while not ok(n):
            n = int(n * 1.1) + 4
            n += (3 - n % 4) % 4
            if n > 2_000_001:
                raise ValueError(f"band_hz={band!r} needs more than 2e6 taps at fs_hz={self.fs_hz!r}")
        # walk down while still ok
        while n - 4 >= 7 and ok(n - 4):
            n -= 4
        return n

    # -- analysis -----------------------------------------------------------
    def frequency_response(self, f_hz, remove_delay: bool = False) -> np.ndarray:
        """Complex response of the FIR at ``f_hz`` (Hz).

        With ``remove_delay=True`` the linear phase of ``delay_s`` is removed,
        leaving ``cos(theta) + j sin(theta) A(f)``.
        """
        f = _freq_array(f_hz)
        _, h = signal.freqz(self.taps, [1.0], worN=f, fs=self.fs_hz)
        if remove_delay:
            h = h * np.exp(2j * np.pi * f * self.delay_s)
        return h

    def analog_response(self, f_hz) -> np.ndarray:
        """The ideal phaser it approximates: ``exp(j*theta*sign(f))``."""
        return IdealPhaser(self.angle_deg).frequency_response(f_hz)

    def phase_error_deg(self, f_hz) -> np.ndarray:
        """Phase error (deg) at ``f_hz`` after removing ``delay_s``."""
        h = self.frequency_response(f_hz, remove_delay=True)
        return np.degrees(np.angle(h * np.exp(-1j * np.radians(self.angle_deg) * np.sign(_freq_array(f_hz)))))

    def max_phase_error_deg(self, band_hz, n_points: int = 2001) -> float:
        """Worst phase error (deg) over ``band_hz`` (delay removed)."""
        f1, f2 = _check_band(band_hz, self.fs_hz)
        f = np.linspace(f1, f2, n_points)
        return float(np.max(np.abs(self.phase_error_deg(f))))

    def phase_error_band_hz(self, tol_deg: float = 1.0) -> Tuple[float, float]:
        """Widest band around ``fs/4`` (Hz) where the phase error is below ``tol_deg``."""
        nyq = 0.5 * self.fs_hz
        f = np.linspace(0.0, nyq, 20001)[1:-1]
        good = np.abs(self.phase_error_deg(f)) < tol_deg
        i0 = int(np.argmin(np.abs(f - 0.5 * nyq)))
        if not good[i0]:
            raise ValueError(f"phase error exceeds tol_deg={tol_deg!r} even at fs/4")
        lo = i0
        while lo > 0 and good[lo - 1]:
            lo -= 1
        hi = i0
        while hi < f.size - 1 and good[hi + 1]:
            hi += 1
        return float(f[lo]), float(f[hi])

    # -- streaming ----------------------------------------------------------
    def step(self, x: float) -> float:
        """Process one sample; the output is delayed by ``delay_s``."""
        if not math.isfinite(x):
            raise ValueError(f"sample must be finite, got {x!r}")
        n = self.numtaps
        p = self._pos
        buf = self._buf
        buf[p] = x
        buf[p + n] = x
        p += 1
        if p == n:
            p = 0
        self._pos = p
        # buf[p : p + n] holds the last n samples, oldest first
        if self._sparse:
            return self._centre * buf[p + self._d] + sum(
                map(mul, self._taps_odd, buf[p + self._start:p + n:2])
            )
        return sum(map(mul, self._taps_rev, buf[p:p + n]))

    def filter(self, x) -> np.ndarray:
        """Process an array (continues and updates the streaming state)."""
        x = finite_signal("signal", x)
        n = self.numtaps
        p = self._pos
        hist = np.asarray(self._buf[p:p + n][1:], dtype=float)  # last n-1 samples
        full = np.concatenate([hist, x])
        y = np.convolve(full, self.taps, mode="valid") if x.size else np.zeros(0)
        # update ring buffer with the last n samples
        last = full[-n:] if full.size >= n else np.concatenate([np.zeros(n - full.size), full])
        self._buf = [float(v) for v in last] * 2
        self._pos = 0
        return y

    def reset(self, x0: float = 0.0) -> None:
        """Fill the delay line with ``x0`` (output ``cos(theta) x0`` for a constant input)."""
        v = finite("sample", x0)
        self._buf = [v] * (2 * self.numtaps)
        self._pos = 0


def _hilbert_phase_error(h_hilbert, band, fs, theta_rad, n_points=801) -> float:
    f = np.linspace(band[0], band[1], n_points)
    d = (h_hilbert.size - 1) // 2
    _, hr = signal.freqz(h_hilbert, [1.0], worN=f, fs=fs)
    a = np.real(hr * np.exp(2j * np.pi * f * d / fs) * 1j)  # amplitude A(f), ~ +1
    ph = np.arctan2(math.sin(theta_rad) * a, math.cos(theta_rad))
    return float(np.degrees(np.max(np.abs(ph - theta_rad))))


# ---------------------------------------------------------------------------
# PD phaser
# ---------------------------------------------------------------------------
class PDPhaser(Phaser):
    """PD phaser for one design frequency (Sec. VI-B): ``y = cos(theta) u + (sin(theta)/w0) du/dt``.

    Discrete form: ``y[n] = b0 u[n] + b1 u[n-1]``, i.e. a proportional term
    plus a backward difference, with the two coefficients solved so that the
    discrete response at ``f0`` is exactly ``exp(j*theta)`` (unit gain, phase
    ``theta``)::

        w  = 2 pi f0 / fs
        b0 = sin(w + theta) / sin(w),   b1 = -sin(theta) / sin(w)

    This is the backward difference corrected for its half-sample delay: as
    ``fs -> inf`` it tends to ``cos(theta) u + (sin(theta)/w0) (u[n]-u[n-1]) fs``.

    Parameters
    ----------
    angle_deg : float
        Phase lead at ``f0`` (deg), ``|angle_deg| < 90``.
    f0_hz : float
        Design frequency (Hz), ``0 < f0 < fs/2``.
    fs_hz : float
        Sampling rate (Hz).

    Notes
    -----
    Away from ``f0`` the phase of the prototype is ``atan((f/f0) tan(theta))``
    and its gain ``sqrt(cos^2 + (f/f0)^2 sin^2)``: for 45 deg, ``f = f0 (1 +/- 0.1)``
    is within about +/-2.9 deg, ``f0 (1 +/- 0.035)`` within +/-1 deg.  A
    variable PD is not provided (use the variable lead phaser).
    """

    delay_s = 0.0

    def __init__(self, angle_deg: float, f0_hz: float, fs_hz: float):
        self.angle_deg = _check_angle(angle_deg)
        self.fs_hz = sample_rate(fs_hz)
        f0 = float(f0_hz)
        if not math.isfinite(f0) or f0 <= 0.0:
            raise ValueError(f"f0_hz must be finite and > 0, got {f0_hz!r}")
        if f0 >= 0.5 * self.fs_hz:
            raise ValueError(f"f0_hz={f0_hz!r} must be below the Nyquist frequency {0.5 * self.fs_hz!r} Hz")
        self.f0_hz = f0
        th = math.radians(self.angle_deg)
        w = 2.0 * math.pi * f0 / self.fs_hz
        self.b0 = math.sin(w + th) / math.sin(w)
        self.b1 = -math.sin(th) / math.sin(w)
        self._u1 = 0.0

    def step(self, x: float) -> float:
        """Process one sample."""
        if not math.isfinite(x):
            raise ValueError(f"sample must be finite, got {x!r}")
        y = self.b0 * x + self.b1 * self._u1
        self._u1 = x
        return y

    def filter(self, x) -> np.ndarray:
        """Process an array (continues and updates the state)."""
        x = finite_signal("signal", x)
        if x.size == 0:
            return x.copy()
        prev = np.concatenate([[self._u1], x[:-1]])
        self._u1 = float(x[-1])
        return self.b0 * x + self.b1 * prev

    def reset(self, x0: float = 0.0) -> None:
        """Set the previous sample to ``x0``."""
        self._u1 = finite("sample", x0)

    def frequency_response(self, f_hz) -> np.ndarray:
        """Discrete response ``b0 + b1 exp(-j w)`` at ``f_hz`` (Hz)."""
        f = _freq_array(f_hz)
        return self.b0 + self.b1 * np.exp(-2j * np.pi * f / self.fs_hz)

    def analog_response(self, f_hz) -> np.ndarray:
        """Prototype ``cos(theta) + j (f/f0) sin(theta)``."""
        f = _freq_array(f_hz)
        th = math.radians(self.angle_deg)
        return math.cos(th) + 1j * (f / self.f0_hz) * math.sin(th)


# ---------------------------------------------------------------------------
# lead phaser design
# ---------------------------------------------------------------------------
def _oustaloup(gamma: float, wb: float, wh: float, n: int):
    k = np.arange(1, n + 1)
    r = wh / wb
    wz = wb * r ** ((2 * k - 1 - gamma) / (2 * n))
    wp = wb * r ** ((2 * k - 1 + gamma) / (2 * n))
    return wz, wp


def _lead_phase(w: np.ndarray, wz: np.ndarray, wp: np.ndarray) -> np.ndarray:
    return np.sum(np.arctan(w[:, None] / wz[None, :]), axis=1) - np.sum(
        np.arctan(w[:, None] / wp[None, :]), axis=1
    )


@functools.lru_cache(maxsize=256)
def _placement_extension_cached(order: int, ratio_key: float) -> float:
    ratio = ratio_key
    w = np.geomspace(1.0, ratio, 1000)
    gamma = 0.5
    best, best_e = 1.0, np.inf
    for e in np.geomspace(1.0, 10.0, 121):
        wz, wp = _oustaloup(gamma, 1.0 / e, ratio * e, order)
        err = np.max(np.abs(_lead_phase(w, wz, wp) - gamma * np.pi / 2))
        if err < best_e - 1e-12:
            best, best_e = float(e), err
    return best


def placement_extension(order: int, band_hz: Tuple[float, float]) -> float:
    """Widening factor ``e`` of the Oustaloup placement band used by :func:`design_lead`.

    Oustaloup's formula places the roots inside ``[w_b, w_h]``, where the
    phase at the edges is only about half the target.  The placement band is
    therefore ``[f1/e, f2*e]`` with ``e`` in ``[1, 10]`` chosen (grid search)
    to minimize the worst phase error over ``[f1, f2]`` for a 45 deg design.
    It depends only on the order and the ratio ``f2/f1``, not on the angle,
    so the roots of a variable phaser move continuously with the angle.

    Parameters
    ----------
    order : int
        Number of zero/pole pairs.
    band_hz : (float, float)
        Band (Hz).

    Returns
    -------
    e : float
        Factor >= 1 (dimensionless).
    """
    n = _check_order(order)
    f1, f2 = _check_band(band_hz)
    return _placement_extension_cached(n, float(f"{f2 / f1:.12g}"))


_REFINE_REG = 1e-4


def _refine(theta_rad: float, wz: np.ndarray, wp: np.ndarray, w1: float, w2: float):
    """Least-squares refinement of interlaced real roots (phase error over the band)."""
    n = wz.size
    lead = theta_rad > 0
    roots = np.empty(2 * n)
    if lead:
        roots[0::2], roots[1::2] = wz, wp
    else:
        roots[0::2], roots[1::2] = wp, wz
    wc = math.sqrt(w1 * w2)
    lr = np.log(roots / wc)
    gaps = np.diff(lr)
    if np.any(gaps <= 0):
        return wz, wp
    q0 = np.concatenate([[lr[0]], np.log(gaps)])
    lw = np.log(np.geomspace(w1, w2, max(256, 48 * n)) / wc)
    # sign of each root's contribution: zeros +, poles -
    s = np.where(np.arange(2 * n) % 2 == 0, 1.0, -1.0)
    if not lead:
        s = -s

    def unpack(q):
        return np.concatenate([[q[0]], q[0] + np.cumsum(np.exp(q[1:]))])

    # A tiny pull towards the Oustaloup positions (weight _REFINE_REG per
    # e-fold) makes the problem well posed: roots far outside the band have
    # almost no effect on the in-band phase and would otherwise drift away.
    l0 = lr.copy()
    reg = _REFINE_REG

    def res(q):
        l = unpack(q)
        ph = np.arctan(np.exp(lw[:, None] - l[None, :])) @ s - theta_rad
        return np.concatenate([ph, reg * (l - l0)])

    def jac(q):
        l = unpack(q)
        d = np.clip(lw[:, None] - l[None, :], -300.0, 300.0)
        jl = -s[None, :] / (2.0 * np.cosh(d))  # d phase / d l_j
        m = np.zeros((2 * n, 2 * n))
        m[:, 0] = 1.0
        eq = np.exp(q[1:])
        for k in range(1, 2 * n):
            m[k:, k] = eq[k - 1]
        return np.vstack([jl @ m, reg * m])

    # bounds: first root at most 2 decades below the band, each log-gap at
    # most the band span plus 2 decades (no overflow, roots stay finite)
    span = math.log(w2 / w1) + 2 * math.log(10.0)
    lo = np.full(2 * n, -np.inf)
    hi = np.full(2 * n, math.log(span))
    lo[0] = math.log(w1 / wc) - 2 * math.log(10.0)
    hi[0] = math.log(w2 / wc)
    q0 = np.clip(q0, lo + 1e-9, hi - 1e-9)
    sol = optimize.least_squares(
        res, q0, jac=jac, bounds=(lo, hi), xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=500
    )
    n_ph = lw.size
    if not np.all(np.isfinite(sol.x)) or np.sum(sol.fun[:n_ph] ** 2) > np.sum(res(q0)[:n_ph] ** 2):
        return wz, wp
    r = np.exp(unpack(sol.x)) * wc
    if lead:
        return r[0::2].copy(), r[1::2].copy()
    return r[1::2].copy(), r[0::2].copy()


def design_lead(
    angle_deg: float,
    band_hz: Tuple[float, float],
    order: int,
    refine: bool = False,
    extension: float | None = None,
):
    """Design an analog lead (or lag) phaser ``C(s) = k prod (s + z_i)/(s + p_i)``.

    A band-limited fractional-order ``s**(theta/90)``: ``order`` real
    zero/pole pairs, interlaced, placed log-uniformly by Oustaloup's
    recursive formula over the widened band ``[f1/e, f2*e]``
    (``e = placement_extension(order, band_hz)`` unless given)::

        w_z,i = w_b (w_h/w_b)**((2i - 1 - g)/(2n)),
        w_p,i = w_b (w_h/w_b)**((2i - 1 + g)/(2n)),   g = theta/90 deg

    With ``refine=True`` the ``2n`` root positions are then adjusted by
    :func:`scipy.optimize.least_squares` to minimize the phase error on a
    log-spaced grid over ``[f1, f2]``; the parametrization (first log-root and
    log-gaps) keeps every root real, negative (left half plane) and the
    zeros and poles interlaced.  ``k > 0`` is set for ``|C| = 1`` at the
    geometric centre ``sqrt(f1 f2)``.

    Parameters
    ----------
    angle_deg : float
        Target phase (deg) over the band, positive = lead, ``|angle_deg| < 90``.
    band_hz : (float, float)
        Operational band ``(f1, f2)`` in Hz, ``0 < f1 < f2``.
    order : int
        Number of zero/pole pairs, >= 1.
    refine : bool
        Least-squares refinement of the root positions.
    extension : float, optional
        Override the placement widening factor (>= 1).

    Returns
    -------
    z, p : ndarray
        Zeros and poles (rad/s, real, negative), ascending in magnitude.
    k : float
        Gain.

    Notes
    -----
    Worst phase error over the band divided by ``|angle_deg|`` (analog
    prototype, angles 5..89 and -5..-85 deg) is tabulated in
    :data:`LEAD_TOLERANCE_DEG_PER_DEG` and in :class:`LeadPhaser`.
    ``angle_deg = 0`` returns cancelling zeros and poles (``C = 1``).

    Examples
    --------
    >>> z, p, k = design_lead(30.0, (0.1, 10.0), 4)
    >>> import numpy as np
    >>> from scipy.signal import freqs_zpk
    >>> _, h = freqs_zpk(z, p, k, worN=[2 * np.pi * 1.0])
    >>> round(float(abs(h[0])), 12)
    1.0
    """
    theta = _check_angle(angle_deg)
    n = _check_order(order)
    f1, f2 = _check_band(band_hz)
    if extension is None:
        e = placement_extension(n, (f1, f2))
    else:
        e = float(extension)
        if not math.isfinite(e) or e < 1.0:
            raise ValueError(f"extension must be finite and >= 1, got {extension!r}")
    w1, w2 = 2 * math.pi * f1, 2 * math.pi * f2
    g = theta / 90.0
    wz, wp = _oustaloup(g, w1 / e, w2 * e, n)
    if refine and theta != 0.0:
        wz, wp = _refine(math.radians(theta), wz, wp, w1, w2)
    wz = np.sort(wz)
    wp = np.sort(wp)
    wc = math.sqrt(w1 * w2)
    mag = np.prod(np.abs(1j * wc + wz) / np.abs(1j * wc + wp))
    k = float(1.0 / mag)
    return -wz, -wp, k


class LeadPhaser(Phaser):
    """Lead (or lag) phaser over a band, discretized with pre-warped Tustin, run as SOS.

    The analog design is :func:`design_lead`; it is discretized with the
    bilinear transform pre-warped at the band's geometric centre
    ``fc = sqrt(f1 f2)`` (so the discrete response at ``fc`` equals the
    analog one: unit gain) and converted to second-order sections
    (:func:`scipy.signal.zpk2sos`).  :meth:`step` runs the sections in
    transposed direct form II with plain Python floats; :meth:`filter` uses
    :func:`scipy.signal.sosfilt` on the same state, with the same result.

    Parameters
    ----------
    angle_deg : float
        Phase (deg) over the band, positive = lead, ``|angle_deg| < 90``.
    band_hz : (float, float)
        ``(f1, f2)`` in Hz, ``0 < f1 < f2 < fs/2``.
    order : int
        Number of zero/pole pairs (>= 1).
    fs_hz : float
        Sampling rate (Hz).
    refine : bool
        Least-squares refinement of the analog roots (see :func:`design_lead`).

    Attributes
    ----------
    analog_zpk : (ndarray, ndarray, float)
        Analog zeros, poles (rad/s) and gain.
    zpk : (ndarray, ndarray, float)
        Discrete zeros, poles and gain.
    sos : ndarray, shape (n_sections, 6)
    center_hz : float
        Geometric centre of the band (Hz), the pre-warping frequency.

    Notes
    -----
    Documented tolerance: worst phase error over ``band_hz`` of the analog
    prototype, as a fraction of ``|angle_deg|`` (max over angles 5..89 and -5..-85 deg,
    1500 log-spaced points; the discrete filter at ``fs = 100 f2`` agrees to
    3 digits)::

        order  decades  Oustaloup  refined
          1       1       0.39      0.33
          2       1       0.17      0.032
          3       1       0.12      0.0026
          4       1       0.07      0.00034
          6       1       0.07      0.00034
          8       1       0.07      0.00037
          2       2       0.24      0.23
          3       2       0.16      0.052
          4       2       0.11      0.011
          6       2       0.064     0.00044
          8       2       0.065     0.00034
          3       3       0.22      0.19
          4       3       0.16      0.064
          6       3       0.064     0.0067
          8       3       0.064     0.00065

    e.g. order 4 over 2 decades at 38 deg: within +/-4.2 deg (Oustaloup),
    +/-0.42 deg (refined).  The discrete filter adds the Tustin warping error,
    zero at ``fc`` and growing towards ``f2``: below 0.05 deg extra for
    ``f2 <= fs/50`` (tested).  The gain over the band varies as
    ``(f/fc)**(angle/90)`` (Bode's gain-phase relation), e.g. a factor 2.6 up or down at
    the edges of a 2-decade band for 38 deg.

    Roots near ``z = 1`` (band far below ``fs``) make the SOS coefficients
    ill-conditioned: the response of the SOS cascade differs from the exact
    zpk one by ~2e-8 (relative) at ``fs/f1 = 1e5`` and ~2.5e-6 at
    ``fs/f1 = 1e6``; prefer a controller rate no higher than needed.
    """

    delay_s = 0.0

    def __init__(
        self,
        angle_deg: float,
        band_hz: Tuple[float, float],
        order: int,
        fs_hz: float,
        refine: bool = False,
    ):
        self.angle_deg = _check_angle(angle_deg)
        self.fs_hz = sample_rate(fs_hz)
        self.band_hz = _check_band(band_hz, self.fs_hz)
        self.order = _check_order(order)
        self.refine = bool(refine)
        z, p, k = design_lead(self.angle_deg, self.band_hz, self.order, refine=self.refine)
        self.analog_zpk = (z, p, k)
        self.center_hz = math.sqrt(self.band_hz[0] * self.band_hz[1])
        self.zpk = _tustin_prewarped(z, p, k, self.fs_hz, self.center_hz)
        self.sos = signal.zpk2sos(*self.zpk)
        self._coef = [tuple(float(c) for c in (s[0], s[1], s[2], s[4], s[5])) for s in self.sos]
        self._state = [[0.0, 0.0] for _ in self._coef]

    # -- streaming ------------------------------------------------------------
    def step(self, x: float) -> float:
        """Process one sample (DF2T cascade, plain floats)."""
        if not math.isfinite(x):
            raise ValueError(f"sample must be finite, got {x!r}")
        v = x
        for (b0, b1, b2, a1, a2), st in zip(self._coef, self._state):
            y = b0 * v + st[0]
            st[0] = b1 * v - a1 * y + st[1]
            st[1] = b2 * v - a2 * y
            v = y
        return v

    def filter(self, x) -> np.ndarray:
        """Process an array with :func:`scipy.signal.sosfilt` (continues the same state)."""
        x = finite_signal("signal", x)
        zi = np.array(self._state, dtype=float)
        y, zf = signal.sosfilt(self.sos, x, zi=zi)
        self._state = [[float(a), float(b)] for a, b in zf]
        return y

    def reset(self, x0: float = 0.0) -> None:
        """Steady state for the constant input ``x0`` (``sosfilt_zi`` scaled by ``x0``)."""
        v = finite("sample", x0)
        zi = signal.sosfilt_zi(self.sos) * v
        self._state = [[float(a), float(b)] for a, b in zi]

    @property
    def state(self):
        """Copy of the DF2T state, shape (n_sections, 2) (the ``zi`` of sosfilt)."""
        return np.array(self._state, dtype=float)

    # -- analysis -------------------------------------------------------------
    def frequency_response(self, f_hz) -> np.ndarray:
        """Response of the discrete SOS cascade at ``f_hz`` (Hz)."""
        f = _freq_array(f_hz)
        _, h = signal.sosfreqz(self.sos, worN=f, fs=self.fs_hz)
        return h

    def analog_response(self, f_hz) -> np.ndarray:
        """Response of the analog prototype at ``f_hz`` (Hz)."""
        f = _freq_array(f_hz)
        z, p, k = self.analog_zpk
        _, h = signal.freqs_zpk(z, p, k, worN=2 * np.pi * f)
        return h

    def __repr__(self) -> str:
        return (
            f"LeadPhaser(angle_deg={self.angle_deg!r}, band_hz={self.band_hz!r}, "
            f"order={self.order!r}, fs_hz={self.fs_hz!r}, refine={self.refine!r})"
        )


def _tustin_prewarped(z, p, k, fs_hz: float, f_warp_hz: float):
    """Bilinear transform with pre-warping at ``f_warp_hz`` (exact response there)."""
    wc = 2 * math.pi * f_warp_hz
    fs_eff = wc / (2.0 * math.tan(wc / (2.0 * fs_hz)))
    zd, pd, kd = signal.bilinear_zpk(z, p, k, fs_eff)
    return np.real_if_close(zd), np.real_if_close(pd), float(np.real(kd))
