"""Preisach hysteresis operator: turning-point stack + Everett function.

The classical Preisach model writes the output as a weighted sum of relays,

.. math:: y(t) = \\iint_{\\alpha \\ge \\beta} \\mu(\\alpha, \\beta)\\,
          \\gamma_{\\alpha\\beta}[u](t)\\, d\\alpha\\, d\\beta ,

where each relay :math:`\\gamma_{\\alpha\\beta}` switches to ``+1`` when the
input reaches ``u >= alpha`` and to ``-1`` when it reaches ``u <= beta``.
The density ``mu`` vanishes outside the limiting triangle
``u_min <= beta <= alpha <= u_max``; an input beyond that range drives every
relay up (or down), which is the operator's own saturation.

The memory of the model is the staircase interface in the limiting
triangle, i.e. the alternating sequence of dominant past input extrema
(wiping-out property).  With the Everett function

.. math:: E(\\alpha, \\beta) = \\iint_{T(\\alpha,\\beta)} \\mu ,\\qquad
          T(\\alpha,\\beta) = \\{(a, b): \\beta \\le b \\le a \\le \\alpha\\},

the output is a signed sum of ``E`` over the stack corners.
:class:`PreisachOperator` keeps, with every stored extremum, the output
reached at that extremum, so one sample costs one Everett evaluation plus
the (amortised O(1)) removal of wiped-out extrema; the per-sample cost does
not depend on the stack depth at all.  :class:`RelayGridPreisach` is the
plain ``n x n`` relay grid used as a reference.

Everett functions provided: :class:`GaussianEverett` (Gaussian bias
distribution, possibly split / asymmetric, times a shifted exponential
coercivity distribution; closed form), :class:`UniformEverett` and
:class:`TabulatedEverett` (the exact Everett function of a finite set of
relays, e.g. of a :class:`RelayGridPreisach`).
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from typing import Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from .checks import finite

__all__ = [
    "Everett",
    "GaussianEverett",
    "UniformEverett",
    "TabulatedEverett",
    "SumEverett",
    "PreisachOperator",
    "RelayGridPreisach",
    "demagnetizing_sequence",
    "INITIAL_STATES",
]

#: Accepted values of the ``initial`` argument of the operators.
INITIAL_STATES = ("negative_saturation", "positive_saturation", "demagnetized")

_SQRT2 = math.sqrt(2.0)
_INV_SQRT_PI = 1.0 / math.sqrt(math.pi)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@runtime_checkable
class Everett(Protocol):
    """Protocol of an Everett function.

    Attributes
    ----------
    u_min, u_max : float
        Limiting triangle ``u_min <= beta <= alpha <= u_max`` (input units).

    Methods
    -------
    value(alpha, beta)
        Integral of the Preisach density over the triangle
        ``{(a, b): beta <= b <= a <= alpha}``; vectorised, 0 for
        ``alpha <= beta``.  Output units.
    density(alpha, beta)
        The Preisach density (output units per input unit squared).

    An Everett object may also provide ``scalar(alpha, beta) -> float``, a
    plain-float fast path used by :class:`PreisachOperator` on every
    sample; otherwise ``float(value(alpha, beta))`` is used.
    """

    u_min: float
    u_max: float

    def value(self, alpha, beta): ...

    def density(self, alpha, beta): ...


def _check_range(u_min: float, u_max: float) -> tuple[float, float]:
    lo = finite("u_min", u_min)
    hi = finite("u_max", u_max)
    if not lo < hi:
        raise ValueError(f"u_min must be < u_max, got u_min={lo!r}, u_max={hi!r}")
    return lo, hi


def _erfcx(x: float) -> float:
    """Scaled complementary error function ``exp(x**2) erfc(x)`` for ``x >= 0``."""
    if x < 25.0:
        return math.erfc(x) * math.exp(x * x)
    # Asymptotic series; relative error < 1e-16 for x >= 25.
    r = 1.0 / (2.0 * x * x)
    s = 1.0 + r * (-1.0 + r * (3.0 + r * (-15.0 + r * (105.0 + r * (-945.0 + r * 10395.0)))))
    return s * _INV_SQRT_PI / x


class _EverettBase:
    """Shared helpers: vectorised ``value`` from the scalar fast path."""

    u_min: float
    u_max: float

    def scalar(self, alpha: float, beta: float) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def value(self, alpha, beta):
        """Everett function (vectorised); see :class:`Everett`.

        Parameters
        ----------
        alpha, beta : float or array_like
            Corner of the triangle ``T(alpha, beta)``, input units;
            broadcast against each other.

        Returns
        -------
        float or ndarray
            Integral of the density over ``T(alpha, beta)``, output units.
        """
        a = np.asarray(alpha, dtype=float)
        b = np.asarray(beta, dtype=float)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise ValueError("alpha and beta must be finite")
        if a.ndim == 0 and b.ndim == 0:
            return self.scalar(float(a), float(b))
        a, b = np.broadcast_arrays(a, b)
        out = np.empty(a.shape, dtype=float)
        f = self.scalar
        for idx, (x, y) in enumerate(zip(a.ravel().tolist(), b.ravel().tolist())):
            out.flat[idx] = f(x, y)
        return out

    @property
    def saturation_output(self) -> float:
        """Output at positive saturation, ``E(u_max, u_min)`` (output units)."""
        return self.scalar(self.u_max, self.u_min)


class GaussianEverett(_EverettBase):
    """Everett function of a Gaussian-bias / exponential-coercivity density.

    In the rotated coordinates ``c = (alpha + beta) / 2`` (bias) and
    ``h = (alpha - beta) / 2`` (half width, coercivity) the density is

    .. math:: \\mu(\\alpha, \\beta) = \\tfrac{W}{2}\\, p(c)\\, w(h),\\qquad
              w(h) = \\tfrac{1}{\\lambda} e^{-(h - h_0)/\\lambda}\\ (h \\ge h_0),

    with ``p`` a (split) normal density of centre ``centre`` and spreads
    ``spread`` (``(s_lo, s_hi)`` below/above the centre: asymmetric loops;
    a single value: symmetric loops), and ``mu = 0`` outside the limiting
    triangle.  Relays narrower than ``2 h0`` carry no weight, so ``h0`` sets
    the coercivity of the major loop and ``lambda`` how much it spreads;
    ``h0 = 0`` gives Rayleigh-like behaviour (lag growing with amplitude).

    The triangle integral is closed form (error functions and
    exponentials, evaluated with overflow-free scaled forms):

    .. math:: E = W\\,[P(\\alpha - h_0) - P(\\beta + h_0) - D_1 - D_2],

    ``D_1 = int_0^T e^{-t/lambda} p(alpha - h0 - t) dt``,
    ``D_2 = int_0^T e^{-t/lambda} p(beta + h0 + t) dt``,
    ``T = (alpha - beta)/2 - h0``, ``P`` the CDF of ``p``.

    Parameters
    ----------
    weight : float
        ``W``, total mass of the density before truncation to the limiting
        triangle (output units).  Positive saturation outputs
        ``E(u_max, u_min) <= W``.
    centre : float
        Centre of the bias distribution (input units).
    spread : float or (float, float)
        Standard deviation(s) of the bias distribution (input units);
        ``(s_lo, s_hi)`` for a split normal.
    coercivity : float
        ``h0 >= 0``, smallest relay half width (input units).
    coercivity_scale : float
        ``lambda > 0``, decay length of the coercivity distribution (input
        units).
    u_min, u_max : float
        Limiting triangle (input units).

    Examples
    --------
    >>> ev = GaussianEverett(weight=1.0, spread=0.4, coercivity=0.2,
    ...                      coercivity_scale=0.1, u_min=-2.0, u_max=2.0)
    >>> round(ev.value(2.0, -2.0), 6) <= 1.0
    True
    """

    def __init__(
        self,
        weight: float = 1.0,
        centre: float = 0.0,
        spread: float | Sequence[float] = 0.3,
        coercivity: float = 0.0,
        coercivity_scale: float = 0.2,
        u_min: float = -1.0,
        u_max: float = 1.0,
    ) -> None:
        self.weight = finite("weight", weight)
        if self.weight < 0.0:
            raise ValueError(f"weight must be >= 0, got {self.weight!r}")
        self.centre = finite("centre", centre)
        if np.ndim(spread) == 0:
            s_lo = s_hi = finite("spread", spread)
        else:
            sp = tuple(spread)
            if len(sp) != 2:
                raise ValueError(f"spread must be a float or (s_lo, s_hi), got {spread!r}")
            s_lo = finite("spread[0]", sp[0])
            s_hi = finite("spread[1]", sp[1])
        if not (s_lo > 0.0 and s_hi > 0.0):
            raise ValueError(f"spread must be > 0, got {spread!r}")
        self.spread = (s_lo, s_hi)
        self.coercivity = finite("coercivity", coercivity)
        if self.coercivity < 0.0:
            raise ValueError(f"coercivity must be >= 0, got {self.coercivity!r}")
        self.coercivity_scale = finite("coercivity_scale", coercivity_scale)
        if not self.coercivity_scale > 0.0:
            raise ValueError(f"coercivity_scale must be > 0, got {self.coercivity_scale!r}")
        self.u_min, self.u_max = _check_range(u_min, u_max)
        span = self.u_max - self.u_min
        if span / self.coercivity_scale > 600.0:
            raise ValueError(
                f"coercivity_scale={self.coercivity_scale!r} too small for the input range "
                f"{span!r} (need (u_max - u_min)/coercivity_scale <= 600)")
        self._k = 1.0 / self.coercivity_scale
        tot = s_lo + s_hi
        self._c_lo = 2.0 * s_lo / tot
        self._c_hi = 2.0 * s_hi / tot

    def __repr__(self) -> str:
        return (f"GaussianEverett(weight={self.weight!r}, centre={self.centre!r}, "
                f"spread={self.spread!r}, coercivity={self.coercivity!r}, "
                f"coercivity_scale={self.coercivity_scale!r}, u_min={self.u_min!r}, "
                f"u_max={self.u_max!r})")

    # -- bias distribution -------------------------------------------------
    def _cdf(self, x: float) -> float:
        m = self.centre
        s_lo, s_hi = self.spread
        if x < m:
            return 0.5 * self._c_lo * math.erfc((m - x) / (s_lo * _SQRT2))
        return 1.0 - 0.5 * self._c_hi * math.erfc((x - m) / (s_hi * _SQRT2))

    def _piece(self, z: float, s: float, ta: float, tb: float) -> float:
        """``int_ta^tb exp(-k t) phi((t - z)/s)/s dt`` for ``0 <= ta <= tb``."""
        if tb <= ta:
            return 0.0
        k = self._k
        ks = k * s
        wa = (ta - z) / s + ks
        wb = (tb - z) / s + ks
        if wa >= 0.0:
            ga = math.exp(-k * ta - 0.5 * ((ta - z) / s) ** 2)
            gb = math.exp(-k * tb - 0.5 * ((tb - z) / s) ** 2)
            return 0.5 * (_erfcx(wa / _SQRT2) * ga - _erfcx(wb / _SQRT2) * gb)
        if wb <= 0.0:
            ga = math.exp(-k * ta - 0.5 * ((ta - z) / s) ** 2)
            gb = math.exp(-k * tb - 0.5 * ((tb - z) / s) ** 2)
            return 0.5 * (_erfcx(-wb / _SQRT2) * gb - _erfcx(-wa / _SQRT2) * ga)
        # wa < 0 < wb implies z > k s**2 >= 0: the prefactor is <= 1.
        pre = math.exp(-k * z + 0.5 * ks * ks)
        return pre * 0.5 * (math.erfc(-wb / _SQRT2) - math.erfc(-wa / _SQRT2))

    def scalar(self, alpha: float, beta: float) -> float:
        """Plain-float Everett function (hot path of the operator)."""
        lo = self.u_min
        hi = self.u_max
        a = hi if alpha > hi else (lo if alpha < lo else alpha)
        b = hi if beta > hi else (lo if beta < lo else beta)
        h0 = self.coercivity
        t_max = 0.5 * (a - b) - h0
        if t_max <= 0.0:
            return 0.0
        m = self.centre
        s_lo, s_hi = self.spread
        c_lo = self._c_lo
        c_hi = self._c_hi
        piece = self._piece
        if s_lo == s_hi:
            d1 = piece(a - h0 - m, s_lo, 0.0, t_max)
            d2 = piece(m - b - h0, s_lo, 0.0, t_max)
            e = self._cdf(a - h0) - self._cdf(b + h0) - d1 - d2
            return self.weight * e if e > 0.0 else 0.0
        # D1: x(t) = a - h0 - t, on the high side of the centre for t < tau1.
        z1 = a - h0 - m
        tau1 = min(max(z1, 0.0), t_max)
        d1 = c_hi * piece(z1, s_hi, 0.0, tau1) + c_lo * piece(z1, s_lo, tau1, t_max)
        # D2: x(t) = b + h0 + t, on the low side of the centre for t < tau2.
        z2 = m - b - h0
        tau2 = min(max(z2, 0.0), t_max)
        d2 = c_lo * piece(z2, s_lo, 0.0, tau2) + c_hi * piece(z2, s_hi, tau2, t_max)
        e = self._cdf(a - h0) - self._cdf(b + h0) - d1 - d2
        return self.weight * e if e > 0.0 else 0.0

    def density(self, alpha, beta):
        """Preisach density ``mu(alpha, beta)`` (output units / input units**2)."""
        a = np.asarray(alpha, dtype=float)
        b = np.asarray(beta, dtype=float)
        c = 0.5 * (a + b)
        h = 0.5 * (a - b)
        s = np.where(c < self.centre, self.spread[0], self.spread[1])
        coef = np.where(c < self.centre, self._c_lo, self._c_hi)
        p = coef * np.exp(-0.5 * ((c - self.centre) / s) ** 2) * _INV_SQRT_2PI / s
        w = np.where(h >= self.coercivity,
                     self._k * np.exp(-self._k * np.maximum(h - self.coercivity, 0.0)), 0.0)
        inside = (b >= self.u_min) & (a <= self.u_max) & (a >= b)
        out = np.where(inside, 0.5 * self.weight * p * w, 0.0)
        return float(out) if out.ndim == 0 else out


class UniformEverett(_EverettBase):
    """Everett function of a uniform density over the limiting triangle.

    ``mu = weight / ((u_max - u_min)**2 / 2)``, so
    ``E(alpha, beta) = weight * (alpha' - beta')**2 / (u_max - u_min)**2`` with
    ``alpha', beta'`` clipped to the limiting triangle.

    Parameters
    ----------
    u_min, u_max : float
        Limiting triangle (input units).
    weight : float
        Total mass, i.e. the output at positive saturation (output units).
    """

    def __init__(self, u_min: float = -1.0, u_max: float = 1.0, weight: float = 1.0) -> None:
        self.u_min, self.u_max = _check_range(u_min, u_max)
        self.weight = finite("weight", weight)
        if self.weight < 0.0:
            raise ValueError(f"weight must be >= 0, got {self.weight!r}")
        self._scale = self.weight / (self.u_max - self.u_min) ** 2

    def __repr__(self) -> str:
        return f"UniformEverett(u_min={self.u_min!r}, u_max={self.u_max!r}, weight={self.weight!r})"

    def scalar(self, alpha: float, beta: float) -> float:
        lo = self.u_min
        hi = self.u_max
        a = hi if alpha > hi else (lo if alpha < lo else alpha)
        b = hi if beta > hi else (lo if beta < lo else beta)
        d = a - b
        return self._scale * d * d if d > 0.0 else 0.0

    def density(self, alpha, beta):
        a = np.asarray(alpha, dtype=float)
        b = np.asarray(beta, dtype=float)
        inside = (b >= self.u_min) & (a <= self.u_max) & (a >= b)
        out = np.where(inside, 2.0 * self._scale, 0.0)
        return float(out) if out.ndim == 0 else out


class TabulatedEverett(_EverettBase):
    """Exact Everett function of a finite set of relays.

    ``E(alpha, beta)`` is the total weight of the relays with
    ``beta <= beta_r`` and ``alpha_r <= alpha`` -- exactly the relays a
    :class:`RelayGridPreisach` switches in the triangle ``T(alpha, beta)``
    (a relay goes up when ``u >= alpha_r`` and down when ``u <= beta_r``).
    A :class:`PreisachOperator` built on it therefore reproduces the relay
    grid to rounding error.  Evaluation: two bisections and a table look-up.

    Parameters
    ----------
    alpha, beta, weight : array_like
        Up/down thresholds (input units, ``beta < alpha``) and weights
        (output units) of each relay; equal lengths.
    u_min, u_max : float, optional
        Limiting triangle; default the extreme thresholds.
    """

    def __init__(self, alpha, beta, weight, u_min: float | None = None,
                 u_max: float | None = None) -> None:
        a = np.asarray(alpha, dtype=float).ravel()
        b = np.asarray(beta, dtype=float).ravel()
        w = np.asarray(weight, dtype=float).ravel()
        if not (a.size == b.size == w.size) or a.size == 0:
            raise ValueError(
                f"alpha, beta, weight must be non-empty and of equal length, got "
                f"{a.size}, {b.size}, {w.size}")
        for name, arr in (("alpha", a), ("beta", b), ("weight", w)):
            bad = ~np.isfinite(arr)
            if bad.any():
                raise ValueError(f"{name} must be finite, got {arr[bad][0]!r} at index "
                                 f"{int(np.flatnonzero(bad)[0])}")
        if np.any(b >= a):
            i = int(np.flatnonzero(b >= a)[0])
            raise ValueError(f"relay {i} needs beta < alpha, got alpha={a[i]!r}, beta={b[i]!r}")
        lo = float(b.min()) if u_min is None else finite("u_min", u_min)
        hi = float(a.max()) if u_max is None else finite("u_max", u_max)
        if lo > b.min() or hi < a.max():
            raise ValueError(f"relays lie outside [u_min, u_max] = [{lo!r}, {hi!r}]")
        self.u_min, self.u_max = _check_range(lo, hi)
        ua = np.unique(a)
        ub = np.unique(b)
        ia = np.searchsorted(ua, a)
        ib = np.searchsorted(ub, b)
        grid = np.zeros((ua.size, ub.size))
        np.add.at(grid, (ia, ib), w)
        # C[i, j] = sum of weights with alpha index < i and beta index >= j.
        c = np.zeros((ua.size + 1, ub.size + 1))
        c[1:, :-1] = np.cumsum(grid[:, ::-1], axis=1)[:, ::-1].cumsum(axis=0)
        self._alphas = ua.tolist()
        self._betas = ub.tolist()
        self._table = c.tolist()
        self.n_relays = int(a.size)
        self._relays = (a, b, w)

    def scalar(self, alpha: float, beta: float) -> float:
        return self._table[bisect_right(self._alphas, alpha)][bisect_left(self._betas, beta)]

    @property
    def relays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(alpha, beta, weight)`` arrays of the relays."""
        return self._relays

    def density(self, alpha, beta):
        """Not a density (point masses): returns 0 away from relays.

        Provided for protocol completeness; use :attr:`relays`.
        """
        a = np.asarray(alpha, dtype=float)
        out = np.zeros(np.broadcast(a, np.asarray(beta, dtype=float)).shape)
        return float(out) if out.ndim == 0 else out


class SumEverett(_EverettBase):
    """Everett function of a sum of densities (e.g. a coercive and a Rayleigh part).

    ``E = sum_i E_i``; the limiting triangle is the union of the parts'
    (each part keeps its own truncation).

    Parameters
    ----------
    *parts : Everett
        At least one Everett object.
    """

    def __init__(self, *parts) -> None:
        if not parts:
            raise ValueError("SumEverett needs at least one part, got none")
        for i, p in enumerate(parts):
            if not (hasattr(p, "value") and hasattr(p, "u_min") and hasattr(p, "u_max")):
                raise ValueError(f"part {i} is not an Everett function: {p!r}")
        self.parts = tuple(parts)
        self.u_min, self.u_max = _check_range(min(p.u_min for p in parts),
                                              max(p.u_max for p in parts))
        self._scalars = tuple(getattr(p, "scalar", None) or
                              (lambda a, b, _v=p.value: float(_v(a, b))) for p in parts)

    def __repr__(self) -> str:
        return "SumEverett(" + ", ".join(repr(p) for p in self.parts) + ")"

    def scalar(self, alpha: float, beta: float) -> float:
        total = 0.0
        for f in self._scalars:
            total += f(alpha, beta)
        return total

    def density(self, alpha, beta):
        out = sum(np.asarray(p.density(alpha, beta), dtype=float) for p in self.parts)
        return float(out) if np.ndim(out) == 0 else out


def demagnetizing_sequence(u_min: float, u_max: float, n_cycles: int = 100) -> list[float]:
    """Input extrema of the AC demagnetisation used by ``initial='demagnetized'``.

    Alternating extrema ``c + r a_k, c - r a_k`` with linearly decaying
    ``a_k = 1 - k / n_cycles`` (``k = 0 .. n_cycles - 1``), ``c`` and ``r`` the
    centre and half width of ``[u_min, u_max]``, followed by ``c``.  The
    resulting staircase approximates the line ``alpha + beta = 2 c`` within
    ``r / n_cycles`` (input units).

    Returns
    -------
    list of float
        The extrema, in order, ending with the centre.
    """
    lo, hi = _check_range(u_min, u_max)
    n = int(n_cycles)
    if n < 1:
        raise ValueError(f"n_cycles must be >= 1, got {n_cycles!r}")
    c = 0.5 * (lo + hi)
    r = 0.5 * (hi - lo)
    seq: list[float] = []
    for k in range(n):
        a = 1.0 - k / n
        seq.append(c + r * a)
        seq.append(c - r * a)
    seq.append(c)
    return seq


def _check_initial(initial: str) -> str:
    if initial not in INITIAL_STATES:
        raise ValueError(f"initial must be one of {INITIAL_STATES}, got {initial!r}")
    return initial


def _bad_sample(u) -> ValueError:
    return ValueError(f"input sample must be finite, got {u!r}")


class PreisachOperator:
    """Preisach operator evaluated on the stack of dominant input extrema.

    The state is the list of alternating dominant extrema (turning points)
    ``p_0, p_1, ..., p_n`` with, for each, the output reached there; ``p_0`` is
    a saturation corner (``u_min`` or ``u_max``).  For the current input
    ``u`` on the segment leaving ``p_n``,

    * ``y = y(p_n) + 2 E(u, p_n)`` while increasing,
    * ``y = y(p_n) - 2 E(p_n, u)`` while decreasing.

    A new extremum that passes the previous extremum of the same kind wipes
    out both stored points (wiping-out property); minor loops between the
    same two extrema are then closed and congruent.  Inputs beyond
    ``[u_min, u_max]`` saturate the operator (all relays up/down).

    Parameters
    ----------
    everett : Everett
        Everett function (e.g. :class:`GaussianEverett`).  Its ``scalar``
        method is used on the hot path when present.
    initial : {'negative_saturation', 'positive_saturation', 'demagnetized'}
        State set by :meth:`reset`: all relays down (input at ``u_min``), all
        up (input at ``u_max``), or after the AC demagnetisation of
        :func:`demagnetizing_sequence` (input at the centre of the range).
    demag_cycles : int
        Number of cycles of the demagnetising sequence.

    Notes
    -----
    Outputs are ``-1/+1`` relay sums: negative saturation outputs
    ``-E(u_max, u_min)``.  :meth:`step` uses plain Python floats; one sample
    costs one Everett evaluation (a few microseconds).

    Examples
    --------
    >>> op = PreisachOperator(UniformEverett(-1.0, 1.0, 1.0))
    >>> op.step(1.0)   # from negative saturation to positive saturation
    1.0
    >>> op.step(0.0)
    0.5
    """

    def __init__(self, everett: Everett, initial: str = "negative_saturation",
                 demag_cycles: int = 100) -> None:
        if not hasattr(everett, "value"):
            raise ValueError(f"everett must provide value(alpha, beta), got {everett!r}")
        self.everett = everett
        self.u_min, self.u_max = _check_range(everett.u_min, everett.u_max)
        scalar = getattr(everett, "scalar", None)
        if scalar is None:
            value = everett.value
            scalar = lambda a, b: float(value(a, b))  # noqa: E731
        self._E: Callable[[float, float], float] = scalar
        self._e0 = float(scalar(self.u_max, self.u_min))
        self.initial = _check_initial(initial)
        self.demag_cycles = int(demag_cycles)
        if self.demag_cycles < 1:
            raise ValueError(f"demag_cycles must be >= 1, got {demag_cycles!r}")
        self.reset()

    # -- state --------------------------------------------------------------
    def reset(self, initial: str | None = None) -> None:
        """Reset to ``initial`` (default: the constructor's ``initial``)."""
        init = self.initial if initial is None else _check_initial(initial)
        e0 = self._e0
        if init == "positive_saturation":
            self._pts = [self.u_max]
            self._cum = [e0]
            self._dir = -1
            self._u = self.u_max
            self._y = e0
        else:
            self._pts = [self.u_min]
            self._cum = [-e0]
            self._dir = 1
            self._u = self.u_min
            self._y = -e0
            if init == "demagnetized":
                for v in demagnetizing_sequence(self.u_min, self.u_max, self.demag_cycles):
                    self._step(v)

    @property
    def output(self) -> float:
        """Current output (output units)."""
        return self._y

    @property
    def input(self) -> float:
        """Current input, clipped to ``[u_min, u_max]`` (input units)."""
        return self._u

    @property
    def turning_points(self) -> tuple[float, ...]:
        """Stored dominant extrema, oldest first (saturation corner excluded)."""
        return tuple(self._pts[1:])

    @property
    def saturation_output(self) -> float:
        """Output at positive saturation, ``E(u_max, u_min)``."""
        return self._e0

    @property
    def direction(self) -> int:
        """``+1`` while the input last rose (or from negative saturation), ``-1`` while it fell."""
        return self._dir

    def memory(self) -> tuple[list[float], list[float]]:
        """Copies of the stack: dominant extrema with the saturation corner first, and the
        output reached at each (what an inverse needs to predict the next step)."""
        return list(self._pts), list(self._cum)

    # -- evaluation ----------------------------------------------------------
    def _step(self, u: float) -> float:
        x = self.u_max if u > self.u_max else (self.u_min if u < self.u_min else u)
        cur = self._u
        if x == cur:
            return self._y
        pts = self._pts
        cum = self._cum
        d = self._dir
        if (x > cur) != (d > 0):
            # reversal: the current input becomes a turning point
            pts.append(cur)
            cum.append(self._y)
            d = -d
            self._dir = d
        self._u = x
        if d > 0:
            while len(pts) >= 2 and x >= pts[-2]:
                del pts[-2:]
                del cum[-2:]
            if not pts:
                pts.append(self.u_min)
                cum.append(-self._e0)
            y = cum[-1] + 2.0 * self._E(x, pts[-1])
        else:
            while len(pts) >= 2 and x <= pts[-2]:
                del pts[-2:]
                del cum[-2:]
            if not pts:
                pts.append(self.u_max)
                cum.append(self._e0)
            y = cum[-1] - 2.0 * self._E(pts[-1], x)
        self._y = y
        return y

    def step(self, u: float) -> float:
        """Advance one sample.

        Parameters
        ----------
        u : float
            Input sample (input units); must be finite.

        Returns
        -------
        float
            Output sample (output units).

        Raises
        ------
        ValueError
            If ``u`` is NaN or infinite.
        """
        u = float(u)
        if not math.isfinite(u):
            raise _bad_sample(u)
        return self._step(u)

    def simulate(self, u) -> np.ndarray:
        """Run the operator over an input array (state carries over).

        Parameters
        ----------
        u : array_like
            Input samples (input units), 1-D.

        Returns
        -------
        ndarray
            Output samples, same result as calling :meth:`step` on each.
        """
        x = np.asarray(u, dtype=float).ravel()
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"input sample must be finite, got {x[i]!r} at index {i}")
        step = self._step
        return np.fromiter((step(v) for v in x.tolist()), dtype=float, count=x.size)


class RelayGridPreisach:
    """Reference Preisach model: an explicit ``n x n`` grid of relays.

    The limiting triangle is cut into ``n`` intervals per axis.  Each
    off-diagonal cell holds one relay at its centre, each diagonal
    (half) cell one relay at the centroid of its triangle, so every relay
    has ``beta < alpha``.  Weights are the density's mass in the cell,
    computed exactly from the Everett function by inclusion-exclusion (or
    by the midpoint rule when a bare density callable is given).  A relay
    switches up when ``u >= alpha_r`` and down when ``u <= beta_r``; one
    sample costs O(n**2).

    Parameters
    ----------
    everett_or_density : Everett or callable
        An Everett object, or a vectorised density ``mu(alpha, beta)`` (then
        ``u_min`` and ``u_max`` are required).
    n : int
        Cells per axis.
    initial : str
        As for :class:`PreisachOperator`.
    u_min, u_max : float, optional
        Limiting triangle for a bare density.
    demag_cycles : int
        As for :class:`PreisachOperator`.
    """

    def __init__(self, everett_or_density, n: int = 100, initial: str = "negative_saturation",
                 u_min: float | None = None, u_max: float | None = None,
                 demag_cycles: int = 100) -> None:
        n = int(n)
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n!r}")
        self.n = n
        src = everett_or_density
        if hasattr(src, "value"):
            lo, hi = _check_range(src.u_min if u_min is None else u_min,
                                  src.u_max if u_max is None else u_max)
        else:
            if not callable(src):
                raise ValueError(f"everett_or_density must be an Everett or a callable, got {src!r}")
            if u_min is None or u_max is None:
                raise ValueError("u_min and u_max are required with a bare density")
            lo, hi = _check_range(u_min, u_max)
        self.u_min, self.u_max = lo, hi
        edges = np.linspace(lo, hi, n + 1)
        delta = (hi - lo) / n
        i, j = np.tril_indices(n, k=-1)  # alpha index i > beta index j
        a_off = lo + (i + 0.5) * delta
        b_off = lo + (j + 0.5) * delta
        d = np.arange(n)
        a_diag = lo + (d + 2.0 / 3.0) * delta
        b_diag = lo + (d + 1.0 / 3.0) * delta
        if hasattr(src, "value"):
            E = src.value
            a0, a1 = edges[i], edges[i + 1]
            b0, b1 = edges[j], edges[j + 1]
            w_off = E(a1, b0) - E(a0, b0) - E(a1, b1) + E(a0, b1)
            w_diag = E(edges[d + 1], edges[d])
        else:
            w_off = np.asarray(src(a_off, b_off), dtype=float) * delta * delta
            w_diag = np.asarray(src(a_diag, b_diag), dtype=float) * 0.5 * delta * delta
        self.alpha = np.concatenate([a_off, a_diag])
        self.beta = np.concatenate([b_off, b_diag])
        self.weight = np.concatenate([np.broadcast_to(w_off, a_off.shape),
                                      np.broadcast_to(w_diag, a_diag.shape)]).astype(float)
        self.initial = _check_initial(initial)
        self.demag_cycles = int(demag_cycles)
        if self.demag_cycles < 1:
            raise ValueError(f"demag_cycles must be >= 1, got {demag_cycles!r}")
        self.reset()

    def tabulated_everett(self) -> TabulatedEverett:
        """Exact Everett function of this grid's relays."""
        return TabulatedEverett(self.alpha, self.beta, self.weight, self.u_min, self.u_max)

    def reset(self, initial: str | None = None) -> None:
        """Reset to ``initial`` (default: the constructor's ``initial``)."""
        init = self.initial if initial is None else _check_initial(initial)
        if init == "positive_saturation":
            self.state = np.ones(self.alpha.size)
        else:
            self.state = -np.ones(self.alpha.size)
            if init == "demagnetized":
                for v in demagnetizing_sequence(self.u_min, self.u_max, self.demag_cycles):
                    self._step(v)
        self._y = float(self.weight @ self.state)

    @property
    def output(self) -> float:
        """Current output (output units)."""
        return self._y

    def _step(self, u: float) -> float:
        s = self.state
        s[self.alpha <= u] = 1.0
        s[self.beta >= u] = -1.0
        self._y = float(self.weight @ s)
        return self._y

    def step(self, u: float) -> float:
        """Advance one sample (``ValueError`` for NaN/inf)."""
        u = float(u)
        if not math.isfinite(u):
            raise _bad_sample(u)
        return self._step(u)

    def simulate(self, u) -> np.ndarray:
        """Run the grid over an input array (state carries over)."""
        x = np.asarray(u, dtype=float).ravel()
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"input sample must be finite, got {x[i]!r} at index {i}")
        return np.array([self._step(v) for v in x.tolist()])
