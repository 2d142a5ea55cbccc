"""Variable phaser: a lead phaser whose angle follows the input magnitude.

The hysteretic lag phi(A) of a transducer depends on the input amplitude
(Cruz-Hernández & Hayward 2001, Sec. V-B, VI-C, Fig. 20).  The variable phaser
designs one :class:`~phaser_ros.core.phasers.LeadPhaser` at angle
``theta_j = lag_j`` for each tabulated magnitude ``A_j``, fits an
interpolation of each filter parameter over ``A`` and, at every sample,
evaluates the filter from the current magnitude estimate.

What is interpolated
--------------------
For a designed table (:class:`VariablePhaser`) the interpolated parameters
are the **discrete zeros and poles** of each design (real numbers in
``(-1, 1)`` after the pre-warped Tustin map of Oustaloup's real LHP roots),
sorted, one interpolant per root; each section's gain is recomputed every
time the roots change so that every section, and the whole filter, has
exactly unit gain at the band's geometric centre.  Reasons:

* with ``'pchip'`` or ``'linear'`` interpolation each root stays, on each
  interval, between its values at the two neighbouring knots (piecewise
  monotone interpolation), so the poles stay inside the unit circle and the
  zeros inside as well: stability (and minimum phase) by construction, the
  discrete counterpart of the paper's remark that "the poles will never leave
  the left-hand side of the complex plane";
* since the phase of ``1 - r exp(-jw)`` is monotone in ``r``, the phase at
  every frequency at an intermediate magnitude lies between the phases of
  the neighbouring designs;
* interpolating SOS coefficients instead gives no such guarantee: a
  biquad's ``(a1, a2)`` must stay in the stability triangle, and per-coefficient
  pchip only keeps the pair in the bounding *box* of the two knots, which can
  leave the triangle (see the tests).

Raw SOS coefficient tables (:meth:`VariablePhaser.from_coefficient_table`)
are interpolated coefficient by coefficient, as the user gave them, and are
therefore checked.  In both cases the filter is checked on a fine grid over
the whole magnitude range (``grid_per_interval`` points per interval plus the
knots) and refused with ``ValueError`` if any pole has modulus above
``1 - stability_margin``.

Outside the table
-----------------
For a magnitude below ``A_1`` or above ``A_m`` the coefficients of the end
knot are used ("hold the end values").  This concerns the *filter design*
only; the signal is never clamped.  :attr:`VariablePhaser.magnitude` reports
the true estimate and :attr:`VariablePhaser.in_table_range` says whether it
lies inside the table.

Time variation
--------------
The cascade runs in transposed direct form II; its state is kept across
coefficient changes.  Frozen-coefficient stability is what is checked; the
magnitude estimate moves slowly compared with the filter dynamics (the loop
estimator changes only at input reversals), which is the usual regime in
which frozen-time stability carries over.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from typing import Sequence, Tuple

import numpy as np
from scipy import interpolate, signal

from .checks import finite, finite_signal, sample_rate
from .phasers import (
    LeadPhaser,
    _check_angle,
    _check_band,
    _check_order,
    _freq_array,
)

__all__ = [
    "VariablePhaser",
    "InstantaneousMagnitude",
    "LoopAmplitudeEstimator",
    "make_estimator",
]

_INTERPOLATIONS = ("pchip", "linear", "cubic")


# ---------------------------------------------------------------------------
# magnitude estimators
# ---------------------------------------------------------------------------
class InstantaneousMagnitude:
    """Magnitude estimate ``|m(t)|`` (the paper's Fig. 20 abscissa).

    Examples
    --------
    >>> est = InstantaneousMagnitude()
    >>> est.update(-2.5)
    2.5
    """

    def __init__(self):
        self.value = 0.0

    def update(self, m: float) -> float:
        """Take one sample of the scheduling signal; return ``|m|``."""
        if not math.isfinite(m):
            raise ValueError(f"magnitude signal must be finite, got {m!r}")
        v = abs(m)
        self.value = v
        return v

    def reset(self, m0: float = 0.0) -> None:
        """Set the estimate to ``|m0|``."""
        self.value = abs(finite("sample", m0))

    def __repr__(self) -> str:
        return "InstantaneousMagnitude()"


class LoopAmplitudeEstimator:
    """Loop amplitude: half the peak-to-peak between the last two input reversals.

    A reversal is declared when the input has moved back from its running
    extreme by more than ``dead_band`` (same units as the input); the extreme
    itself is the reversal value.  At each reversal the estimate becomes
    ``|r_k - r_{k-1}| / 2`` (``r_k`` the reversal values); between reversals
    it is held.  Until two reversals have been seen after :meth:`reset`, the
    estimate is the initial value given to :meth:`reset`.  The starting
    sample is not a reversal.  For a sine of amplitude ``A`` (any offset) the
    estimate is ``A`` from the second reversal on, updated every half period
    with a detection delay of about ``dead_band / (A w)`` s.

    Parameters
    ----------
    dead_band : float
        Reversal threshold (input units, >= 0); set it above the noise
        peak-to-peak.  ``0`` declares a reversal on any strict decrease
        after a rise (or increase after a fall).
    """

    def __init__(self, dead_band: float = 0.0):
        db = float(dead_band)
        if not math.isfinite(db) or db < 0.0:
            raise ValueError(f"dead_band must be finite and >= 0, got {dead_band!r}")
        self.dead_band = db
        self.reset(0.0)

    def reset(self, m0: float = 0.0) -> None:
        """Forget the reversals; the estimate is ``|m0|`` until two reversals are seen."""
        self.value = abs(finite("sample", m0))
        self._start = None  # first sample after reset
        self._dir = 0  # +1 rising, -1 falling, 0 unknown
        self._ext = 0.0  # running extreme in the current direction
        self._last_rev = None  # value of the last reversal
        self.n_reversals = 0

    def update(self, m: float) -> float:
        """Take one sample of the scheduling signal; return the current estimate."""
        if not math.isfinite(m):
            raise ValueError(f"magnitude signal must be finite, got {m!r}")
        d = self._dir
        if d > 0:
            if m > self._ext:
                self._ext = m
            elif m < self._ext - self.dead_band:
                self._reversal(self._ext)
                self._dir = -1
                self._ext = m
        elif d < 0:
            if m < self._ext:
                self._ext = m
            elif m > self._ext + self.dead_band:
                self._reversal(self._ext)
                self._dir = 1
                self._ext = m
        else:
            s = self._start
            if s is None:
                self._start = m
            elif m > s + self.dead_band:
                self._dir = 1
                self._ext = m
            elif m < s - self.dead_band:
                self._dir = -1
                self._ext = m
        return self.value

    def _reversal(self, r: float) -> None:
        self.n_reversals += 1
        if self._last_rev is not None:
            self.value = 0.5 * abs(r - self._last_rev)
        self._last_rev = r

    def __repr__(self) -> str:
        return f"LoopAmplitudeEstimator(dead_band={self.dead_band!r})"


def make_estimator(estimator="loop", dead_band: float = 0.0):
    """Build a magnitude estimator from a name or pass an object through.

    Parameters
    ----------
    estimator : {'loop', 'instantaneous'} or object
        An object must have ``update(m) -> float`` and ``reset(m0)``.
    dead_band : float
        For ``'loop'``.
    """
    if isinstance(estimator, str):
        if estimator == "loop":
            return LoopAmplitudeEstimator(dead_band)
        if estimator == "instantaneous":
            return InstantaneousMagnitude()
        raise ValueError(f"estimator must be 'loop' or 'instantaneous', got {estimator!r}")
    if not (hasattr(estimator, "update") and hasattr(estimator, "reset")):
        raise ValueError(f"estimator object needs update() and reset(), got {estimator!r}")
    return estimator


# ---------------------------------------------------------------------------
# interpolation over magnitude
# ---------------------------------------------------------------------------
class _Interpolant:
    """Piecewise-cubic interpolant of a coefficient vector over magnitude.

    Holds ``breaks`` (knots) and, for each interval, a list of
    ``(c3, c2, c1, c0)`` tuples (plain floats) evaluated by Horner's rule in
    ``dx = A - A_i``; outside ``[A_1, A_m]`` the end values are held.
    """

    def __init__(self, knots: np.ndarray, values: np.ndarray, kind: str):
        self.knots = knots
        self.values = values
        self.kind = kind
        m = knots.size
        if m == 1:
            self.pp = None
            self.rows = []
        else:
            if kind == "pchip":
                pp = interpolate.PchipInterpolator(knots, values, axis=0)
            elif kind == "cubic":
                pp = interpolate.CubicSpline(knots, values, axis=0)
            elif kind == "linear":
                slope = np.diff(values, axis=0) / np.diff(knots)[:, None]
                c = np.stack([slope, values[:-1]])
                pp = interpolate.PPoly(c, knots)
            else:  # pragma: no cover - validated by caller
                raise ValueError(kind)
            c = np.asarray(pp.c, dtype=float)
            if c.shape[0] < 4:
                c = np.concatenate([np.zeros((4 - c.shape[0],) + c.shape[1:]), c])
            # exact knot values as constant terms (equality at the knots)
            c[3] = values[:-1]
            self.pp = pp
            self.c = c
            self.rows = [
                [tuple(float(v) for v in c[:, i, j]) for j in range(values.shape[1])] for i in range(m - 1)
            ]
        self.first = [float(v) for v in values[0]]
        self.last = [float(v) for v in values[-1]]
        self.inner = [float(v) for v in knots[1:-1]]
        self.knots_list = [float(v) for v in knots]
        self.lo = float(knots[0])
        self.hi = float(knots[-1])

    def __call__(self, a: float):
        """Values at magnitude ``a`` (plain floats), end values held."""
        if a <= self.lo:
            return self.first
        if a >= self.hi:
            return self.last
        i = bisect_right(self.inner, a)
        dx = a - self.knots_list[i]
        return [((c3 * dx + c2) * dx + c1) * dx + c0 for c3, c2, c1, c0 in self.rows[i]]

    def evaluate(self, a: np.ndarray) -> np.ndarray:
        """Vectorized evaluation (held outside the range), shape (len(a), ncoef)."""
        a = np.asarray(a, dtype=float)
        out = np.empty((a.size, self.values.shape[1]))
        if self.pp is None:
            out[:] = self.values[0]
            return out
        i = np.clip(np.searchsorted(self.knots, a, side="right") - 1, 0, self.knots.size - 2)
        dx = a - self.knots[i]
        c = self.c[:, i, :]  # (4, n, ncoef)
        out = ((c[0] * dx[:, None] + c[1]) * dx[:, None] + c[2]) * dx[:, None] + c[3]
        out[a <= self.lo] = self.values[0]
        out[a >= self.hi] = self.values[-1]
        return out


def _pole_radius(a1: np.ndarray, a2: np.ndarray) -> np.ndarray:
    """Largest root modulus of ``z**2 + a1 z + a2`` (elementwise)."""
    disc = a1 * a1 - 4.0 * a2
    sq = np.sqrt(np.abs(disc))
    real = np.maximum(np.abs(-a1 + sq), np.abs(-a1 - sq)) * 0.5
    cplx = np.sqrt(np.abs(a2))
    return np.where(disc >= 0.0, real, cplx)


def _parse_table(table):
    if hasattr(table, "amplitudes") and hasattr(table, "lag_deg"):
        amps, angles = table.amplitudes, table.lag_deg  # compensation angle = +lag
    else:
        try:
            amps, angles = table
        except (TypeError, ValueError):
            raise ValueError(
                "table must be a PhaseTable (amplitudes, lag_deg) or a pair (amplitudes, angles_deg), "
                f"got {table!r}"
            ) from None
    amps = _check_amplitudes(amps)
    angles = np.atleast_1d(np.asarray(angles, dtype=float))
    if angles.shape != amps.shape:
        raise ValueError(f"angles_deg has shape {angles.shape}, amplitudes {amps.shape}: they must match")
    for a in angles:
        _check_angle(a)
    return amps, angles


def _check_amplitudes(amps) -> np.ndarray:
    a = np.atleast_1d(np.asarray(amps, dtype=float))
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"amplitudes must be a non-empty 1-D sequence, got {amps!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"amplitudes must be finite, got {amps!r}")
    if np.any(a < 0.0):
        raise ValueError(f"amplitudes must be >= 0, got {amps!r}")
    if np.any(np.diff(a) <= 0.0):
        raise ValueError(f"amplitudes must be strictly increasing, got {amps!r}")
    return a


# ---------------------------------------------------------------------------
# variable phaser
# ---------------------------------------------------------------------------
class VariablePhaser:
    """Lead phaser whose angle is scheduled on the input magnitude.

    Parameters
    ----------
    table : PhaseTable or (amplitudes, angles_deg)
        Either an object with ``.amplitudes`` and ``.lag_deg`` (the measured
        hysteretic lag, compensated by a lead of the same number of degrees)
        or a pair of sequences: magnitudes ``A_j`` (strictly increasing,
        >= 0, same units as ``magnitude_signal``) and compensation angles
        (deg, positive = lead, ``|angle| < 90``).
    band_hz : (float, float)
        Operational band (Hz) of every design, ``0 < f1 < f2 < fs/2``.
    order : int
        Lead order (zero/pole pairs).
    fs_hz : float
        Sampling rate (Hz).
    estimator : {'loop', 'instantaneous'} or estimator object
        Magnitude estimator fed with ``magnitude_signal``:
        :class:`LoopAmplitudeEstimator` (default) or
        :class:`InstantaneousMagnitude` (``|m|``, the paper's Fig. 20).
    interpolation : {'pchip', 'linear', 'cubic'}
        Interpolation of each discrete root over magnitude.  ``'pchip'``
        (default) and ``'linear'`` are stable by construction; ``'cubic'``
        (not-a-knot spline) may overshoot and is checked.
    refine : bool
        Least-squares refinement of each design (see
        :func:`~phaser_ros.core.phasers.design_lead`).
    dead_band : float
        Dead band of the loop estimator (input units).
    stability_margin : float
        Refuse if any pole modulus exceeds ``1 - stability_margin`` anywhere
        on the magnitude grid.
    grid_per_interval : int
        Grid points per knot interval for the stability check.

    Attributes
    ----------
    amplitudes, angles_deg : ndarray
        The table.
    designs : list of LeadPhaser
        The fixed phasers at the knots.
    angle_deg : float
        Table angle (deg) interpolated at the current magnitude (end values
        held outside the table).
    magnitude : float
        Current magnitude estimate (not clamped).
    in_table_range : bool
        Whether ``magnitude`` lies in ``[A_1, A_m]``.

    Notes
    -----
    Per-sample cost (CPython 3.11, shared 2-core machine, best of 5 x 20000
    steps): order 4 about 5 us/step when the magnitude changes every sample
    (``'instantaneous'``), about 0.8 us/step when it is unchanged (the
    ``'loop'`` estimator changes only at reversals); order 8: 7.4 / 1.1 us.
    Checked below 20 us by ``tests/test_variable_phaser.py::test_step_cost``.

    With ``'instantaneous'`` (``|m|``) the coefficients move twice per input
    period, much faster than the filter's slowest poles (near ``f1``): the
    output then differs from the quasi-static response (the frozen filter at
    the current magnitude).  For a piezo-like table (1.5..4 deg over 1:7) the
    difference is about 4 % of the amplitude; for a 5..50 deg table it is of
    the order of the signal itself.  The ``'loop'`` estimator (piecewise
    constant magnitude) does not have this problem.

    Examples
    --------
    >>> vp = VariablePhaser(([1.0, 4.0, 7.0], [1.5, 3.0, 4.0]), (0.05, 5.0), 4, 1000.0)
    >>> y = vp.step(0.1, 2.0)
    """

    def __init__(
        self,
        table,
        band_hz: Tuple[float, float],
        order: int,
        fs_hz: float,
        estimator="loop",
        interpolation: str = "pchip",
        refine: bool = False,
        dead_band: float = 0.0,
        stability_margin: float = 1e-9,
        grid_per_interval: int = 64,
    ):
        amps, angles = _parse_table(table)
        fs = sample_rate(fs_hz)
        band = _check_band(band_hz, fs)
        n = _check_order(order)
        designs = [LeadPhaser(float(a), band, n, fs, refine=refine) for a in angles]
        values = []
        for d in designs:
            z, p, _ = d.zpk
            if np.max(np.abs(np.imag(z))) > 1e-12 or np.max(np.abs(np.imag(p))) > 1e-12:
                raise ValueError("lead design produced complex roots; cannot interpolate roots")  # pragma: no cover
            values.append(np.concatenate([np.sort(np.real(z)), np.sort(np.real(p))]))
        self.band_hz = band
        self.order = n
        self.refine = bool(refine)
        self.designs = designs
        self.center_hz = math.sqrt(band[0] * band[1])
        self._sin2 = math.sin(math.pi * self.center_hz / fs) ** 2
        self._init_common(amps, angles, np.array(values), fs, "roots", interpolation, estimator,
                          dead_band, stability_margin, grid_per_interval)

    # -- alternative constructor ----------------------------------------------
    @classmethod
    def from_coefficient_table(
        cls,
        amplitudes: Sequence[float],
        sos_list,
        fs_hz: float,
        interpolation: str = "pchip",
        estimator="loop",
        angles_deg: Sequence[float] | None = None,
        dead_band: float = 0.0,
        stability_margin: float = 1e-9,
        grid_per_interval: int = 64,
    ) -> "VariablePhaser":
        """Variable filter from raw SOS tables, interpolated coefficient by coefficient.

        Parameters
        ----------
        amplitudes : sequence of float
            Magnitudes ``A_j`` (strictly increasing, >= 0).
        sos_list : sequence of array_like, each (n_sections, 6)
            Discrete SOS ``[b0, b1, b2, a0, a1, a2]`` at each magnitude; rows
            are normalized by ``a0``.  Every table must have the same number
            of sections.
        fs_hz : float
            Sampling rate (Hz).
        interpolation : {'pchip', 'linear', 'cubic'}
        estimator, dead_band, stability_margin, grid_per_interval
            As for :class:`VariablePhaser`.
        angles_deg : sequence of float, optional
            Nominal angle at each knot, for :attr:`angle_deg` reporting
            (NaN if omitted).

        Raises
        ------
        ValueError
            If the interpolated filter has a pole of modulus above
            ``1 - stability_margin`` at any grid magnitude (knots included).
        """
        amps = _check_amplitudes(amplitudes)
        fs = sample_rate(fs_hz)
        try:
            tables = [np.atleast_2d(np.asarray(s, dtype=float)) for s in sos_list]
        except (TypeError, ValueError):
            raise ValueError(f"sos_list must be a sequence of (n_sections, 6) arrays, got {sos_list!r}") from None
        if len(tables) != amps.size:
            raise ValueError(f"sos_list has {len(tables)} tables for {amps.size} amplitudes")
        shape = tables[0].shape
        if len(shape) != 2 or shape[1] != 6:
            raise ValueError(f"each SOS table must have shape (n_sections, 6), got {shape}")
        values = []
        for j, t in enumerate(tables):
            if t.shape != shape:
                raise ValueError(f"SOS table {j} has shape {t.shape}, expected {shape}")
            if not np.all(np.isfinite(t)):
                raise ValueError(f"SOS table {j} (amplitude {amps[j]!r}) has non-finite coefficients")
            if np.any(t[:, 3] == 0.0):
                raise ValueError(f"SOS table {j} (amplitude {amps[j]!r}) has a0 = 0")
            t = t / t[:, 3:4]
            values.append(t[:, [0, 1, 2, 4, 5]].ravel())
        if angles_deg is None:
            angles = np.full(amps.size, np.nan)
        else:
            angles = np.atleast_1d(np.asarray(angles_deg, dtype=float))
            if angles.shape != amps.shape:
                raise ValueError(f"angles_deg has shape {angles.shape}, amplitudes {amps.shape}")
        self = cls.__new__(cls)
        self.band_hz = None
        self.order = None
        self.refine = False
        self.designs = None
        self.center_hz = None
        self._sin2 = None
        self._init_common(amps, angles, np.array(values), fs, "sos", interpolation, estimator,
                          dead_band, stability_margin, grid_per_interval)
        return self

    # -- shared construction ----------------------------------------------------
    def _init_common(self, amps, angles, values, fs, kind, interpolation, estimator,
                     dead_band, stability_margin, grid_per_interval):
        if interpolation not in _INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {_INTERPOLATIONS}, got {interpolation!r}")
        margin = float(stability_margin)
        if not math.isfinite(margin) or not 0.0 <= margin < 1.0:
            raise ValueError(f"stability_margin must be in [0, 1), got {stability_margin!r}")
        if int(grid_per_interval) != grid_per_interval or grid_per_interval < 2:
            raise ValueError(f"grid_per_interval must be an integer >= 2, got {grid_per_interval!r}")
        self.amplitudes = amps
        self.angles_deg = angles
        self.fs_hz = fs
        self.delay_s = 0.0
        self.interpolation = interpolation
        self.stability_margin = margin
        self._kind = kind
        self._interp = _Interpolant(amps, values, interpolation)
        ang = angles.reshape(-1, 1)
        self._angle_interp = _Interpolant(amps, ang, interpolation) if np.all(np.isfinite(ang)) else None
        if kind == "roots":
            self._n_sections = (self.order + 1) // 2
        else:
            self._n_sections = values.shape[1] // 5
        self._grid = self._magnitude_grid(int(grid_per_interval))
        self.check_stability()
        self._estimator = make_estimator(estimator, dead_band)
        self._state = [[0.0, 0.0] for _ in range(self._n_sections)]
        self._a_key = None
        self.magnitude = 0.0
        self.reset()

    def _magnitude_grid(self, per_interval: int) -> np.ndarray:
        a = self.amplitudes
        if a.size == 1:
            return a.copy()
        pieces = [np.linspace(a[i], a[i + 1], per_interval + 1)[:-1] for i in range(a.size - 1)]
        return np.concatenate(pieces + [a[-1:]])

    # -- coefficient evaluation ---------------------------------------------------
    def _sections_from_values(self, vals):
        """Plain-float section tuples (b0, b1, b2, a1, a2) from interpolated values."""
        if self._kind == "sos":
            return [tuple(vals[5 * i:5 * i + 5]) for i in range(self._n_sections)]
        n = self.order
        z = vals[:n]
        p = vals[n:]
        # |1 - r exp(-jw)|^2 = (1 - r)^2 + 4 r sin^2(w/2): no cancellation for
        # roots near z = 1 (low band at a high rate)
        h = self._sin2
        out = []
        for i in range(0, n - 1, 2):
            za, zb, pa, pb = z[i], z[i + 1], p[i], p[i + 1]
            gz = ((1.0 - za) ** 2 + 4.0 * za * h) * ((1.0 - zb) ** 2 + 4.0 * zb * h)
            gp = ((1.0 - pa) ** 2 + 4.0 * pa * h) * ((1.0 - pb) ** 2 + 4.0 * pb * h)
            k = math.sqrt(gp / gz)
            out.append((k, -k * (za + zb), k * za * zb, -(pa + pb), pa * pb))
        if n % 2:
            za, pa = z[-1], p[-1]
            k = math.sqrt(((1.0 - pa) ** 2 + 4.0 * pa * h) / ((1.0 - za) ** 2 + 4.0 * za * h))
            out.append((k, -k * za, 0.0, -pa, 0.0))
        return out

    def _set_magnitude(self, a: float) -> None:
        interp = self._interp
        if a <= interp.lo:
            key = -1.0
        elif a >= interp.hi:
            key = -2.0
        else:
            key = a
        if key == self._a_key:
            return
        self._a_key = key
        self._coef = self._sections_from_values(interp(a))
        ai = self._angle_interp
        self.angle_deg = ai(a)[0] if ai is not None else float("nan")

    def sos_at(self, magnitude: float) -> np.ndarray:
        """SOS array ``(n_sections, 6)`` of the frozen filter at ``magnitude`` (end values held)."""
        a = finite("sample", magnitude)
        secs = self._sections_from_values(self._interp(a))
        return np.array([[b0, b1, b2, 1.0, a1, a2] for b0, b1, b2, a1, a2 in secs])

    def angle_at(self, magnitude: float) -> float:
        """Table angle (deg) interpolated at ``magnitude`` (end values held)."""
        a = finite("sample", magnitude)
        return self._angle_interp(a)[0] if self._angle_interp is not None else float("nan")

    def check_stability(self) -> float:
        """Check every section's poles on the magnitude grid; return the largest pole modulus.

        Raises
        ------
        ValueError
            Naming the magnitude, section and modulus of the first violation.
        """
        vals = self._interp.evaluate(self._grid)
        ns = self._n_sections
        if self._kind == "roots":
            n = self.order
            radius = np.abs(vals[:, n:])  # real poles
            sec = np.arange(n) // 2
        else:
            a1 = vals[:, 3::5]
            a2 = vals[:, 4::5]
            radius = _pole_radius(a1, a2)
            sec = np.arange(ns)
        if not np.all(np.isfinite(radius)):
            bad = np.argwhere(~np.isfinite(radius))[0]
            raise ValueError(
                f"interpolated filter has non-finite poles at magnitude {float(self._grid[bad[0]])!r}"
            )
        limit = 1.0 - self.stability_margin
        knot_rows = np.searchsorted(self._grid, self.amplitudes)
        bad = np.argwhere(radius[knot_rows] > limit)
        if bad.size:
            g, j = bad[0]
            raise ValueError(
                f"table entry {int(g)} (magnitude {float(self.amplitudes[g])!r}) is unstable: section "
                f"{int(sec[j])} has a pole of modulus {float(radius[knot_rows[g], j])!r} > "
                f"1 - stability_margin = {limit!r}"
            )
        bad = np.argwhere(radius > limit)
        if bad.size:
            g, j = bad[0]
            raise ValueError(
                f"interpolated filter is unstable: section {int(sec[j])} has a pole of modulus "
                f"{float(radius[g, j])!r} > 1 - stability_margin = {limit!r} at magnitude "
                f"{float(self._grid[g])!r} between stable table entries (interpolation={self.interpolation!r})"
            )
        self.max_pole_radius = float(np.max(radius))
        return self.max_pole_radius

    # -- streaming ------------------------------------------------------------------
    @property
    def estimator(self):
        """The magnitude estimator object."""
        return self._estimator

    @property
    def in_table_range(self) -> bool:
        return self._interp.lo <= self.magnitude <= self._interp.hi

    def step(self, x: float, magnitude_signal: float) -> float:
        """Process one sample.

        Parameters
        ----------
        x : float
            Filter input (e.g. the tracking error).
        magnitude_signal : float
            Signal whose magnitude schedules the angle (e.g. the reference).

        Returns
        -------
        y : float
        """
        if not math.isfinite(x):
            raise ValueError(f"sample must be finite, got {x!r}")
        a = self._estimator.update(magnitude_signal)
        if a != self.magnitude or self._a_key is None:
            self.magnitude = a
            self._set_magnitude(a)
        v = x
        for (b0, b1, b2, a1, a2), st in zip(self._coef, self._state):
            y = b0 * v + st[0]
            st[0] = b1 * v - a1 * y + st[1]
            st[1] = b2 * v - a2 * y
            v = y
        return v

    def filter(self, x, magnitude_signal) -> np.ndarray:
        """Step through arrays ``x`` and ``magnitude_signal`` (same length)."""
        x = finite_signal("signal", x)
        m = finite_signal("signal", np.broadcast_to(np.asarray(magnitude_signal, dtype=float), x.shape).copy())
        step = self.step
        return np.array([step(xi, mi) for xi, mi in zip(x.tolist(), m.tolist())])

    def reset(self, x0: float = 0.0, m0: float = 0.0) -> None:
        """Reset the estimator to ``m0`` and the filter to the steady state for constant input ``x0``.

        Parameters
        ----------
        x0 : float
            Constant filter input the state is matched to.
        m0 : float
            Initial magnitude estimate (held by the loop estimator until two
            reversals are seen).
        """
        v = finite("sample", x0)
        self._estimator.reset(m0)
        self.magnitude = float(getattr(self._estimator, "value", abs(m0)))
        self._a_key = None
        self._set_magnitude(self.magnitude)
        state = []
        for b0, b1, b2, a1, a2 in self._coef:
            den = 1.0 + a1 + a2
            y = (b0 + b1 + b2) / den * v if den != 0.0 else 0.0
            state.append([y - b0 * v, b2 * v - a2 * y])
            v = y
        self._state = state

    @property
    def state(self) -> np.ndarray:
        """Copy of the DF2T state, shape (n_sections, 2)."""
        return np.array(self._state, dtype=float)

    # -- analysis -------------------------------------------------------------------
    def frequency_response(self, f_hz, magnitude: float) -> np.ndarray:
        """Response (complex) at ``f_hz`` (Hz) of the frozen filter at ``magnitude``."""
        f = _freq_array(f_hz)
        _, h = signal.sosfreqz(self.sos_at(magnitude), worN=f, fs=self.fs_hz)
        return h

    def __repr__(self) -> str:
        return (
            f"VariablePhaser(amplitudes={self.amplitudes.tolist()!r}, angles_deg={self.angles_deg.tolist()!r}, "
            f"band_hz={self.band_hz!r}, order={self.order!r}, fs_hz={self.fs_hz!r}, "
            f"interpolation={self.interpolation!r})"
        )
