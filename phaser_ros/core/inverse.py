"""Inverse-Preisach feed-forward compensation: a Preisach model from data, inverted online.

This is the classical alternative to phase control (the compensator a user
would otherwise pick): identify a Preisach model of the actuator from
measured input/output data, and drive the actuator with the model's inverse
so that the cascade *inverse -> actuator* is (ideally) the identity.

Model
-----
The model output for a command ``u`` (input units) is

.. math:: \\hat y = c + k\\,u + H[u],\\qquad
          H[u](t) = \\iint_{\\alpha \\ge \\beta} \\mu(\\alpha, \\beta)\\,
          \\gamma_{\\alpha\\beta}[u](t)\\, d\\alpha\\, d\\beta ,

with ``c`` an offset, ``k >= 0`` a linear (reversible) gain and ``H`` a
Preisach operator whose density ``mu >= 0`` is **piecewise constant** on a
uniform ``n x n`` grid of cells over the input range ``[u_lo, u_hi]`` seen in
the identification data (:class:`GridEverett`).  Relays are ``-1/+1`` as in
:mod:`phaser_ros.core.preisach`.  A piecewise-constant density has an
Everett function that is piecewise *quadratic* in each corner coordinate, so

* the model output along any monotone branch is continuous and piecewise
  quadratic in ``u`` between grid nodes, and
* the inverse along a branch is found *exactly*: bisection over the grid
  nodes of the branch (O(log n) Everett evaluations), then the root of one
  quadratic (:class:`InversePreisach`).

Identification (:func:`fit_preisach`)
-------------------------------------
From a record ``(u, y)`` (e.g. the stepped-sine identification run of
``phaser-ros identify``, at quasistatic frequencies only, where the actuator
is rate independent): the relay memory (stack of dominant extrema) is
tracked along the whole input, and every selected sample gives one row of a
linear least-squares problem in the unknowns ``(mu_cells, k, c)`` -- the
signed area of the relays that are *up* in each cell is a known function of
the input history.  Non-negativity ``mu >= 0``, ``k >= 0`` is enforced
(:func:`scipy.optimize.lsq_linear`), with a small smoothness penalty on
neighbouring cells (the stepped sine only excites symmetric loops, so the
data alone do not pin every cell).  Only samples taken after the input has
visited both extremes of the record are used: from then on the state of
every relay inside the grid is a function of the input history alone,
whatever the actuator's state before the record (wiping-out property); the
relays outside the grid never switch and sit in the offset ``c``.  The true
parameters of a simulated actuator are never read.

Inversion (:class:`InversePreisach`)
------------------------------------
Per sample, for a desired output ``y_d``: if it lies above the current model
output the inverse ascends, else it descends.  Ascending from the last
minimum, the model output at the previous stored maximum is known (return
point memory); while ``y_d`` lies beyond it the two extrema are wiped out
(exactly what the operator will do), then the branch equation
``c + k u + H_0 + 2 E(u, beta_0) = y_d`` is solved on the remaining branch.
The model is then stepped with the solution, so the inverse carries the
model's memory sample by sample.  Targets beyond the model's saturation are
reached through the linear part ``k u`` alone (``k > 0``) or, with ``k = 0``,
not at all: the inverse then returns the grid edge and counts it
(:attr:`InversePreisach.out_of_range`).

Closed loop (:class:`InverseFeedforwardController`)
---------------------------------------------------
``u = sat(Inv[r] + R[K (e + I)])``: the same loop as
:class:`~phaser_ros.core.control.PhaserController` in ``gain_only`` mode
(same loop gain, integral action, roll-off, limits and one-sample delay),
with its feed-forward ``kff r`` replaced by the inverse model applied to the
reference.  Nothing else is tuned.

Units: input units for ``u`` and the grid, output units for ``y`` and
``c``, output units per input unit for ``k``, output units per input unit
squared for the density.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from .checks import finite, finite_signal

from .control import PhaserController
from .preisach import INITIAL_STATES, PreisachOperator, _check_initial, _EverettBase  # noqa: F401  (re-exported)

__all__ = [
    "GridEverett",
    "PreisachModel",
    "FitReport",
    "fit_preisach",
    "InversePreisach",
    "InverseFeedforwardController",
    "INITIAL_STATES",
]



# ---------------------------------------------------------------------------
# Everett function of a piecewise-constant density
# ---------------------------------------------------------------------------
class GridEverett(_EverettBase):
    """Everett function of a density that is constant on each cell of a uniform grid.

    Cell ``(i, j)`` covers ``alpha in [x_i, x_{i+1}]``, ``beta in [x_j, x_{j+1}]``
    with ``x_i = u_lo + i h``, ``h = (u_hi - u_lo) / n``; only ``i >= j`` carries
    weight, and a diagonal cell ``(i, i)`` only on its half ``beta <= alpha``.

    Parameters
    ----------
    u_lo, u_hi : float
        Grid range (input units), ``u_lo < u_hi``.
    density : array_like, shape (n, n)
        Density per cell (output units per input unit squared), ``>= 0``,
        finite; entries above the diagonal (``j > i``) must be 0.

    Attributes
    ----------
    u_min, u_max : float
        The grid range (the Everett protocol of :mod:`phaser_ros.core.preisach`).
    n : int
        Cells per axis.
    edges : ndarray
        Grid nodes ``x_0 .. x_n``.

    Notes
    -----
    ``E(alpha, beta)`` (the density's integral over the triangle
    ``beta <= b <= a <= alpha``) costs O(1): four look-ups in a 2-D prefix-sum
    table of the off-diagonal cells and one in the diagonal's.  For a fixed
    ``beta`` it is quadratic in ``alpha`` inside each cell, and vice versa.

    Examples
    --------
    >>> ev = GridEverett(-1.0, 1.0, [[0.5, 0.0], [0.5, 0.5]])
    >>> round(ev.value(1.0, -1.0), 12)   # 0.5 * (0.5 + 1 + 0.5) = total mass 1.0
    1.0
    """

    def __init__(self, u_lo: float, u_hi: float, density: Any) -> None:
        lo = finite("u_lo", u_lo)
        hi = finite("u_hi", u_hi)
        if not lo < hi:
            raise ValueError(f"u_lo must be < u_hi, got u_lo={lo!r}, u_hi={hi!r}")
        m = np.array(density, dtype=float)
        if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] < 1:
            raise ValueError(f"density must be a square (n, n) array, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("density must be finite")
        if np.any(m < 0.0):
            i, j = np.argwhere(m < 0.0)[0]
            raise ValueError(f"density must be >= 0, got {m[i, j]!r} in cell ({i}, {j})")
        if np.any(np.triu(m, 1) != 0.0):
            i, j = np.argwhere(np.triu(m, 1) != 0.0)[0]
            raise ValueError(f"density above the diagonal must be 0 (alpha >= beta), got "
                             f"{m[i, j]!r} in cell ({i}, {j})")
        self.u_min = self.u_lo = lo
        self.u_max = self.u_hi = hi
        n = m.shape[0]
        self.n = n
        self.h = (hi - lo) / n
        self.edges = lo + self.h * np.arange(n + 1)
        self._m = m
        off = np.tril(m, -1)
        pref = np.zeros((n + 1, n + 1))
        pref[1:, 1:] = off.cumsum(axis=0).cumsum(axis=1)
        self._p = pref.tolist()
        self._pd = np.concatenate([[0.0], np.cumsum(np.diag(m))]).tolist()
        self._ml = m.tolist()
        self._edges = self.edges.tolist()
        self.total = self.scalar(hi, lo)

    @property
    def density_table(self) -> np.ndarray:
        """Copy of the ``(n, n)`` density table (output units / input units**2)."""
        return self._m.copy()

    def __repr__(self) -> str:
        return (f"GridEverett(u_lo={self.u_lo!r}, u_hi={self.u_hi!r}, n={self.n}, "
                f"total={self.total:.6g})")

    def _cell(self, x: float) -> int:
        i = int((x - self.u_lo) / self.h)
        return 0 if i < 0 else (self.n - 1 if i >= self.n else i)

    def scalar(self, alpha: float, beta: float) -> float:
        """Plain-float ``E(alpha, beta)`` (output units); 0 for ``alpha <= beta``."""
        lo, hi = self.u_lo, self.u_hi
        a = hi if alpha > hi else (lo if alpha < lo else alpha)
        b = hi if beta > hi else (lo if beta < lo else beta)
        if a <= b:
            return 0.0
        h = self.h
        p = self._cell(a)
        q = self._cell(b)
        m = self._ml
        if p == q:
            d = a - b
            return 0.5 * m[p][p] * d * d
        e = self._edges
        ar = a - e[p]
        br = e[q + 1] - b
        P = self._p
        # off-diagonal cells: full rows q<i<p x full cols q<j<i, row p, col q, corner (p, q)
        r1 = P[p][p] - P[q + 1][p] - P[p][q + 1] + P[q + 1][q + 1]
        r2 = P[p + 1][p] - P[p][p] - P[p + 1][q + 1] + P[p][q + 1]
        r3 = P[p][q + 1] - P[q + 1][q + 1] - P[p][q] + P[q + 1][q]
        s = h * h * r1 + h * ar * r2 + h * br * r3 + ar * br * m[p][q]
        pd = self._pd
        d = 0.5 * h * h * (pd[p] - pd[q + 1]) + 0.5 * (m[p][p] * ar * ar + m[q][q] * br * br)
        return s + d

    def density(self, alpha: Any, beta: Any) -> Any:
        """Density at ``(alpha, beta)`` (0 outside the grid or for ``alpha < beta``)."""
        a = np.asarray(alpha, dtype=float)
        b = np.asarray(beta, dtype=float)
        i = np.clip(((a - self.u_lo) / self.h).astype(int), 0, self.n - 1)
        j = np.clip(((b - self.u_lo) / self.h).astype(int), 0, self.n - 1)
        inside = ((a >= self.u_lo) & (a <= self.u_hi) & (b >= self.u_lo) & (b <= self.u_hi)
                  & (a >= b))
        out = np.where(inside, self._m[i, j], 0.0)
        return float(out) if out.ndim == 0 else out

    def cell_areas(self, alpha: float, beta: float) -> np.ndarray:
        """Area of ``T(alpha, beta)`` inside each cell, shape ``(n, n)`` (input units**2).

        ``E(alpha, beta) == sum(density * cell_areas(alpha, beta))``; the basis of
        :func:`fit_preisach`.
        """
        return _cell_areas(self._edges, self.n, self.h, self.u_lo, self.u_hi, alpha, beta)


def _cell_areas(edges: Sequence[float], n: int, h: float, lo: float, hi: float,
                alpha: float, beta: float) -> np.ndarray:
    e = np.asarray(edges)
    a = min(max(alpha, lo), hi)
    b = min(max(beta, lo), hi)
    out = np.zeros((n, n))
    if a <= b:
        return out
    la = np.clip(a - e[:-1], 0.0, h)
    lb = np.clip(e[1:] - b, 0.0, h)
    out = np.tril(np.outer(la, lb), -1)
    top = np.minimum(a, e[1:])
    bot = np.maximum(b, e[:-1])
    d = np.clip(top - bot, 0.0, None)
    out[np.diag_indices(n)] = 0.5 * d * d
    return out


# ---------------------------------------------------------------------------
# operator on the grid Everett
# ---------------------------------------------------------------------------
# ---------------------------------------------------------------------------
# the identified model
# ---------------------------------------------------------------------------
@dataclass
class FitReport:
    """Quality of a :func:`fit_preisach` fit.

    Attributes
    ----------
    rows : int
        Samples used as least-squares rows.
    rms_residual : float
        RMS of ``y - model`` over those rows (output units).
    relative_rms : float
        ``rms_residual`` over the RMS of ``y - mean(y)`` on the rows.
    conditioning_index : int
        First sample after which both input extremes had been visited.
    """

    rows: int
    rms_residual: float
    relative_rms: float
    conditioning_index: int


@dataclass
class PreisachModel:
    """Identified actuator model ``y = c + k u + H[u]`` (see the module docstring).

    Attributes
    ----------
    everett : GridEverett
        Hysteresis part (piecewise-constant density on the grid).
    linear_gain : float
        ``k >= 0`` (output units per input unit).
    offset : float
        ``c`` (output units).
    report : FitReport or None
        How well it fits the identification data.
    """

    everett: GridEverett
    linear_gain: float = 0.0
    offset: float = 0.0
    report: FitReport | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.everett, GridEverett):
            raise ValueError(f"everett must be a GridEverett, got {self.everett!r}")
        self.linear_gain = finite("linear_gain", self.linear_gain)
        if self.linear_gain < 0.0:
            raise ValueError(f"linear_gain must be >= 0, got {self.linear_gain!r}")
        self.offset = finite("offset", self.offset)

    @property
    def u_range(self) -> tuple[float, float]:
        """Input range of the hysteresis grid (input units)."""
        return (self.everett.u_lo, self.everett.u_hi)

    def operator(self, initial: str = "demagnetized") -> PreisachOperator:
        """A fresh hysteresis operator ``H`` of the model."""
        return PreisachOperator(self.everett, initial)

    def simulate(self, u: Any, initial: str = "demagnetized") -> np.ndarray:
        """Model output for a command record, from the state ``initial``."""
        x = np.asarray(u, dtype=float).ravel()
        op = self.operator(initial)
        return self.offset + self.linear_gain * x + op.simulate(x)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (``from_dict`` inverts it)."""
        m = self.everett.density_table
        i, j = np.tril_indices(self.everett.n)
        out = {"u_lo": self.everett.u_lo, "u_hi": self.everett.u_hi, "n": self.everett.n,
               "density_lower": m[i, j].tolist(), "linear_gain": self.linear_gain,
               "offset": self.offset}
        if self.report is not None:
            out["fit"] = {"rows": self.report.rows, "rms_residual": self.report.rms_residual,
                          "relative_rms": self.report.relative_rms,
                          "conditioning_index": self.report.conditioning_index}
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PreisachModel":
        """Rebuild a model from :meth:`to_dict` output (``ValueError`` if malformed)."""
        try:
            n = int(data["n"])
            vals = np.asarray(data["density_lower"], dtype=float)
            lo, hi = float(data["u_lo"]), float(data["u_hi"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a Preisach model description: {exc!r}") from None
        if n < 1 or vals.size != n * (n + 1) // 2:
            raise ValueError(f"density_lower needs n(n+1)/2 = {n * (n + 1) // 2} values for "
                             f"n={n}, got {vals.size}")
        m = np.zeros((n, n))
        m[np.tril_indices(n)] = vals
        rep = data.get("fit")
        report = None if not rep else FitReport(int(rep["rows"]), float(rep["rms_residual"]),
                                                 float(rep["relative_rms"]),
                                                 int(rep["conditioning_index"]))
        return cls(GridEverett(lo, hi, m), float(data.get("linear_gain", 0.0)),
                   float(data.get("offset", 0.0)), report)


def _leg_basis(edges, n, h, lo, hi, pts, cur_u, cur_dir) -> np.ndarray:
    """Cell-area basis of ``H`` for a stack state (see :func:`fit_preisach`)."""
    ca = _cell_areas
    if pts[0] == lo:
        phi = -ca(edges, n, h, lo, hi, hi, lo)
        sign = 2.0
    else:
        phi = ca(edges, n, h, lo, hi, hi, lo)
        sign = -2.0
    seq = list(pts) + [cur_u]
    for a, b in zip(seq[:-1], seq[1:]):
        if sign > 0:  # ascending leg a (min) -> b (max)
            phi += sign * ca(edges, n, h, lo, hi, b, a)
        else:  # descending leg a (max) -> b (min)
            phi += sign * ca(edges, n, h, lo, hi, a, b)
        sign = -sign
    return phi


def fit_preisach(u: Any, y: Any, n: int = 24, rows: Any = None, max_rows: int = 6000,
                 smoothing: float = 1.0) -> PreisachModel:
    """Identify ``y = c + k u + H[u]`` (piecewise-constant density) from a record.

    Parameters
    ----------
    u, y : array_like
        Command (input units) and measured output (output units), 1-D, equal
        length, finite, in time order.  The record must reach its largest and
        smallest input before the rows used (e.g. a conditioning cycle at the
        largest amplitude first).
    n : int
        Grid cells per axis (``>= 2``); ``n (n + 1) / 2`` density unknowns.
    rows : array_like of bool or int, optional
        Samples usable as rows (mask or indices), e.g. those of the quasistatic
        segments; default all.  Only those after both extremes were visited are
        used; at most ``max_rows`` of them, evenly spaced.
    max_rows : int
        Cap on the least-squares rows.
    smoothing : float
        Weight (``>= 0``) of the penalty on density differences between
        neighbouring cells, relative to the data term.  The default 1 is the
        one that best predicts an identified amplitude left out of the fit
        (leave-one-amplitude-out on the simulated presets' identification
        records: the piezo's full plan is best at 1 of 0.01 ... 10, the SMA's
        within 0.5 % of its best); at 1e-2 the density was ill-determined
        between the identified amplitudes (a random 9 % of the rows left out
        moved an inverse loop's M by -27 % ... +33 %, at 1 by under 1 %).

    Returns
    -------
    PreisachModel
        With :attr:`PreisachModel.report` filled in.

    Raises
    ------
    ValueError
        Bad input, a constant input, or no usable row after conditioning.

    Notes
    -----
    The grid spans the input range up to the last row.  Each row is the
    cell-area basis of the relay state at that sample (the signed sum of
    :meth:`GridEverett.cell_areas` over the legs of the stack), plus ``u``
    and ``1``; columns are scaled to unit RMS and solved with
    :func:`scipy.optimize.lsq_linear` under ``mu >= 0, k >= 0``.
    """
    from scipy.optimize import lsq_linear

    ua = finite_signal("u", np.asarray(u, dtype=float).ravel())
    ya = finite_signal("y", np.asarray(y, dtype=float).ravel())
    if ua.size != ya.size or ua.size < 3:
        raise ValueError(f"u and y must have equal lengths >= 3, got {ua.size} and {ya.size}")
    if isinstance(n, bool) or int(n) != n or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    n = int(n)
    if not (math.isfinite(smoothing) and smoothing >= 0.0):
        raise ValueError(f"smoothing must be finite and >= 0, got {smoothing!r}")
    if isinstance(max_rows, bool) or int(max_rows) != max_rows or max_rows < 10:
        raise ValueError(f"max_rows must be an integer >= 10, got {max_rows!r}")
    cand, lo, hi, cond = select_fit_rows(ua, rows, int(max_rows))
    ii, jj = np.tril_indices(n)
    basis = _stack_bases(ua[:int(cand[-1]) + 1], set(cand.tolist()), lo, hi, n)
    a_cells = np.array([b[ii, jj] for b in basis])
    a = np.column_stack([a_cells, ua[cand], np.ones(cand.size)])
    b = ya[cand]
    scale = np.sqrt(np.mean(a * a, axis=0))
    scale[scale == 0.0] = 1.0
    a_full, b_full = a / scale, b
    n_cells = ii.size
    if smoothing > 0:
        r_mat = _smoothness_rows(ii, jj, scale, a.shape[1], smoothing, cand.size,
                                 float(np.std(b) or 1.0))
        if r_mat.size:
            a_full = np.vstack([a_full, r_mat])
            b_full = np.concatenate([b, np.zeros(r_mat.shape[0])])
    lb = np.zeros(a.shape[1])
    ub = np.full(a.shape[1], np.inf)
    lb[-1] = -np.inf
    sol = lsq_linear(a_full, b_full, bounds=(lb, ub), method="bvls", lsmr_tol="auto",
                     max_iter=2000)
    x = sol.x / scale
    x[:-1] = np.maximum(x[:-1], 0.0)
    dens = np.zeros((n, n))
    dens[ii, jj] = x[:n_cells]
    resid = b - a @ x
    rms = float(np.sqrt(np.mean(resid * resid)))
    spread = float(np.sqrt(np.mean((b - b.mean()) ** 2))) or 1.0
    report = FitReport(int(cand.size), rms, rms / spread, int(cond))
    return PreisachModel(GridEverett(lo, hi, dens), float(x[n_cells]), float(x[n_cells + 1]),
                         report)


#: the input has visited an extreme when it came within this fraction of the input range of
#: it: a sampled sine misses its peak by up to ``A (1 - cos(pi / N))`` at N samples per period
#: (6.3e-4 of the range at the 62.5 of a 4 Hz cycle at 250 Hz), so an exact test waited for a
#: later, better-sampled peak -- on the 250 Hz and quick piezo plans the largest amplitude's
#: segments -- and left every row at the lower amplitudes out of the fit
CONDITIONING_TOL = 1e-3


def select_fit_rows(ua: np.ndarray, rows: Any, max_rows: int
                    ) -> tuple[np.ndarray, float, float, int]:
    """The fit's rows: ``(sample indices, input min, input max, conditioning end)``.

    The selected samples (mask or indices) after the input visited both its
    extremes up to the last selected one (within :data:`CONDITIONING_TOL` of
    the input range), at most ``max_rows`` evenly spaced.
    """
    if rows is None:
        cand = np.arange(ua.size)
    else:
        r = np.asarray(rows)
        if r.dtype == bool:
            if r.size != ua.size:
                raise ValueError(f"rows mask has {r.size} entries for {ua.size} samples")
            cand = np.flatnonzero(r)
        else:
            cand = np.unique(r.astype(int))
            if cand.size and (cand[0] < 0 or cand[-1] >= ua.size):
                raise ValueError(f"rows indices must lie in [0, {ua.size}), "
                                 f"got {cand[0]}..{cand[-1]}")
    if cand.size == 0:
        raise ValueError("no rows selected")
    last = int(cand[-1])
    lo = float(ua[:last + 1].min())
    hi = float(ua[:last + 1].max())
    if not hi > lo:
        raise ValueError(f"the input is constant ({lo!r}) up to the last row: nothing to fit")
    tol = CONDITIONING_TOL * (hi - lo)
    i_hi = int(np.argmax(ua[:last + 1] >= hi - tol))
    i_lo = int(np.argmax(ua[:last + 1] <= lo + tol))
    cond = max(i_hi, i_lo)
    cand = cand[cand > cond]
    if cand.size == 0:
        raise ValueError(f"no row after the input visited both extremes (sample {cond}); "
                         "start the record with a cycle at the largest amplitude")
    if cand.size > max_rows:
        cand = cand[np.round(np.linspace(0, cand.size - 1, max_rows)).astype(int)]
    return cand, lo, hi, cond


def _stack_bases(ua: np.ndarray, want: set, lo: float, hi: float, n: int) -> list:
    """Cell-area basis of the relay state at each sample index in ``want``: the stack of
    dominant extrema tracked along ``ua`` (plain floats), as :class:`PreisachOperator` does."""
    ev0 = GridEverett(lo, hi, np.zeros((n, n)))
    edges, h = ev0._edges, ev0.h
    pts, d, cur = [lo], 1, lo
    basis = []
    for k, v in enumerate(ua.tolist()):
        x = hi if v > hi else (lo if v < lo else v)
        if x != cur:
            if (x > cur) != (d > 0):
                pts.append(cur)
                d = -d
            cur = x
            if d > 0:
                while len(pts) >= 2 and x >= pts[-2]:
                    del pts[-2:]
                if not pts:
                    pts.append(lo)
            else:
                while len(pts) >= 2 and x <= pts[-2]:
                    del pts[-2:]
                if not pts:
                    pts.append(hi)
        if k in want:
            basis.append(_leg_basis(edges, n, h, lo, hi, pts, cur, d))
    return basis


def _smoothness_rows(ii: np.ndarray, jj: np.ndarray, scale: np.ndarray, n_cols: int,
                     smoothing: float, n_rows: int, data_sd: float) -> np.ndarray:
    """Penalty rows on density differences between neighbouring cells (scaled columns),
    weighted ``smoothing * sqrt(n_rows / pairs) * data_sd`` against the data rows."""
    index = {(i, j): c for c, (i, j) in enumerate(zip(ii.tolist(), jj.tolist()))}
    reg = []
    for (i, j), c in index.items():
        for nb in ((i + 1, j), (i, j + 1)):
            c2 = index.get(nb)
            if c2 is not None:
                reg.append((c, c2))
    r_mat = np.zeros((len(reg), n_cols))
    if not reg:
        return r_mat
    w = smoothing * math.sqrt(n_rows / len(reg)) * data_sd
    dens_scale = 1.0 / np.mean(1.0 / scale[:ii.size])  # penalty on x_unscaled = x_scaled / scale
    for row, (c1, c2) in enumerate(reg):
        r_mat[row, c1] = w * dens_scale / scale[c1]
        r_mat[row, c2] = -w * dens_scale / scale[c2]
    return r_mat


# ---------------------------------------------------------------------------
# online inverse
# ---------------------------------------------------------------------------
class InversePreisach:
    """Online inverse of a :class:`PreisachModel`, carrying the model's memory.

    Parameters
    ----------
    model : PreisachModel
    initial : str
        Initial state of the model's memory (see :class:`~phaser_ros.core.preisach.PreisachOperator`);
        ``'demagnetized'`` by default (the state of an actuator whose history
        is unknown, after AC demagnetisation).
    u0 : float
        Command at rest after :meth:`reset` (input units).

    Attributes
    ----------
    out_of_range : int
        Targets the model cannot reach (``k = 0`` and beyond its saturation);
        the grid edge was returned for them.

    Notes
    -----
    :meth:`step` costs O(log n) Everett evaluations plus one quadratic (about
    20-40 us in CPython); exact up to rounding: the model driven by the
    returned command outputs the target (tests: 1e-9).

    Examples
    --------
    >>> import numpy as np
    >>> ev = GridEverett(-1.0, 1.0, np.tril(np.full((8, 8), 0.2)))
    >>> inv = InversePreisach(PreisachModel(ev, linear_gain=0.5))
    >>> u = inv.step(0.3)
    >>> round(inv.model_output, 12)
    0.3
    """

    def __init__(self, model: PreisachModel, initial: str = "demagnetized",
                 u0: float = 0.0) -> None:
        if not isinstance(model, PreisachModel):
            raise ValueError(f"model must be a PreisachModel, got {model!r}")
        self.model = model
        self.initial = _check_initial(initial)
        self._op = PreisachOperator(model.everett, initial)
        self._E = model.everett.scalar
        self._k = model.linear_gain
        self._c = model.offset
        self._nodes = model.everett.edges.tolist()
        self.out_of_range = 0
        self.reset(u0)

    def reset(self, u0: float = 0.0) -> None:
        """Memory back to ``initial``, command at ``u0`` (input units)."""
        u0 = finite("u0", u0)
        self._op.reset()
        self._op.step(u0)
        self._u = u0
        self.out_of_range = 0

    @property
    def command(self) -> float:
        """Last command returned (input units)."""
        return self._u

    @property
    def model_output(self) -> float:
        """Model output for the last command (output units)."""
        return self._c + self._k * self._u + self._op.output

    def _solve(self, g, a: float, b: float, target: float) -> float:
        """Root of the increasing piecewise-quadratic ``g`` on ``[a, b]`` (breaks at grid nodes).

        Both branch functions are increasing in ``u``: ascending
        ``... + 2 E(u, beta_0)``, descending ``... - 2 E(alpha_0, u)``.
        """
        nodes = self._nodes
        i0 = bisect_right(nodes, a)
        i1 = bisect_left(nodes, b)
        pts = [a] + nodes[i0:i1] + [b]
        lo_i, hi_i = 0, len(pts) - 1
        # g(pts[lo_i]) on one side of the target, g(pts[hi_i]) on the other
        while hi_i - lo_i > 1:
            mid = (lo_i + hi_i) // 2
            gm = g(pts[mid])
            if gm < target:
                lo_i = mid
            else:
                hi_i = mid
        x0, x1 = pts[lo_i], pts[hi_i]
        g0, g1 = g(x0), g(x1)
        gm = g(0.5 * (x0 + x1))
        cq = 2.0 * (g1 - 2.0 * gm + g0)
        bq = g1 - g0 - cq
        dy = target - g0
        disc = bq * bq + 4.0 * cq * dy
        if disc < 0.0:
            disc = 0.0
        den = bq + math.copysign(math.sqrt(disc), bq) if bq != 0.0 else math.sqrt(disc)
        t = 2.0 * dy / den if den != 0.0 else 0.5
        t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
        return x0 + t * (x1 - x0)

    def step(self, target: float) -> float:
        """Command (input units) that makes the model output ``target`` (output units).

        Raises
        ------
        ValueError
            If ``target`` is NaN or infinite.
        """
        if not math.isfinite(target):
            raise ValueError(f"target must be finite, got {target!r}")
        op = self._op
        u_cur = self._u
        y_op, d_op, e0 = op.output, op.direction, op.saturation_output
        y_cur = self._c + self._k * u_cur + y_op
        if target == y_cur:
            return u_cur
        lo, hi, E, k, c = op.u_min, op.u_max, self._E, self._k, self._c
        pts, cum = op.memory()
        x_cur = op.input  # current input, clipped to the grid
        rising = target > y_cur
        if rising:
            if d_op < 0:
                pts.append(x_cur)
                cum.append(y_op)
            # wipe out stored maxima the target passes (return-point memory)
            while len(pts) >= 2 and target >= c + k * pts[-2] + cum[-2]:
                del pts[-2:]
                del cum[-2:]
            if not pts:
                pts, cum = [lo], [-e0]
            beta0, h0 = pts[-1], cum[-1]
            ceil = pts[-2] if len(pts) >= 2 else hi
            start = max(x_cur, beta0) if d_op > 0 else x_cur

            def g(x, _b=beta0, _h=h0):
                return c + k * x + _h + 2.0 * E(x, _b)

            g_ceil = g(ceil)
            if target > g_ceil:  # beyond saturation: only the linear part moves
                if k > 0.0:
                    u = ceil + (target - g_ceil) / k
                else:
                    u = ceil
                    self.out_of_range += 1
            else:
                a0 = start if start < ceil else ceil
                # below the grid the hysteresis is saturated: only k u moves there
                if u_cur < lo and k > 0.0:
                    g_lo = g(lo)
                    if target <= g_lo:
                        u = u_cur + (target - y_cur) / k
                        return self._apply(u)
                    a0 = lo
                u = self._solve(g, a0, ceil, target)
        else:
            if d_op > 0:
                pts.append(x_cur)
                cum.append(y_op)
            while len(pts) >= 2 and target <= c + k * pts[-2] + cum[-2]:
                del pts[-2:]
                del cum[-2:]
            if not pts:
                pts, cum = [hi], [e0]
            alpha0, h0 = pts[-1], cum[-1]
            floor = pts[-2] if len(pts) >= 2 else lo
            start = min(x_cur, alpha0) if d_op < 0 else x_cur

            def g(x, _a=alpha0, _h=h0):
                return c + k * x + _h - 2.0 * E(_a, x)

            g_floor = g(floor)
            if target < g_floor:
                if k > 0.0:
                    u = floor + (target - g_floor) / k
                else:
                    u = floor
                    self.out_of_range += 1
            else:
                b0 = start if start > floor else floor
                if u_cur > hi and k > 0.0:
                    g_hi = g(hi)
                    if target >= g_hi:
                        u = u_cur + (target - y_cur) / k
                        return self._apply(u)
                    b0 = hi
                u = self._solve(g, floor, b0, target)
        return self._apply(u)

    def _apply(self, u: float) -> float:
        self._op.step(u)
        self._u = u
        return u

    def simulate(self, targets: Any) -> np.ndarray:
        """Commands for a target record (state carries over)."""
        x = np.asarray(targets, dtype=float).ravel()
        if not np.all(np.isfinite(x)):
            i = int(np.flatnonzero(~np.isfinite(x))[0])
            raise ValueError(f"target must be finite, got {x[i]!r} at index {i}")
        step = self.step
        return np.fromiter((step(v) for v in x.tolist()), dtype=float, count=x.size)


class InverseFeedforwardController(PhaserController):
    """``u = sat(Inv[r] + Φ[R[K (e + I)]])``: inverse-model feed-forward, feedback loop.

    A :class:`~phaser_ros.core.control.PhaserController` whose feed-forward
    ``kff r`` is replaced by :class:`InversePreisach` applied to the
    reference, added after the phaser; same loop gain, integral action,
    roll-off, notch, limits and anti-windup (pass them as for the phaser
    controller, or build it from a configuration with
    :func:`phaser_ros.core.design.make_inverse_controller`).  Without a phaser
    (``mode='gain_only'``, the default) the feedback is phaser-free; with one
    (``'fixed'``, ``'variable'``) the phaser sits on the feedback path only,
    in tandem with the plant for the correction the inverse leaves.

    Parameters
    ----------
    inverse : InversePreisach
    loop_gain, fs_hz : float
    phaser : Phaser or VariablePhaser or None
        The feedback path's phaser (``mode`` not ``gain_only``).
    mode : str
        Phaser mode of the feedback path (:data:`~phaser_ros.core.control.MODES`).
    **kwargs
        ``integral_hz``, ``command_limits``, ``rolloff_hz``, ``rolloff_order``,
        ``anti_windup``, ``integral_leak_hz``, ``notch``, ``lag`` as for
        ``PhaserController`` (``feedforward_gain`` is fixed to 0,
        ``magnitude_source`` to ``reference``).
    """

    name = "inverse_preisach"

    def __init__(self, inverse: InversePreisach, loop_gain: float, fs_hz: float,
                 phaser: Any = None, mode: str = "gain_only", **kwargs: Any) -> None:
        if not isinstance(inverse, InversePreisach):
            raise ValueError(f"inverse must be an InversePreisach, got {inverse!r}")
        for bad in ("feedforward_gain", "magnitude_source"):
            if bad in kwargs:
                raise ValueError(f"{bad!r} is fixed by InverseFeedforwardController")
        self.inverse = inverse
        super().__init__(phaser, loop_gain, fs_hz, feedforward_gain=0.0, mode=mode, **kwargs)

    def reset(self, feedback: float = 0.0, command: float = 0.0,
              magnitude: float | None = None) -> None:
        """Bumpless reset: with ``reference == feedback`` the next command is ``command``.

        The inverse restarts from its memory at ``command`` and gives ``f0 =
        Inv[feedback]`` for the first tick; the feedback path (integrator,
        filters, phaser) is reset to hold ``command - f0`` (exact with
        integral action; see :meth:`PhaserController.reset`).
        """
        inv = getattr(self, "inverse", None)
        if inv is None:  # during PhaserController.__init__
            super().reset(feedback, command, magnitude)
            return
        feedback = float(feedback)
        command = float(command)
        if not (math.isfinite(feedback) and math.isfinite(command)):
            raise ValueError(f"feedback and command must be finite, got {feedback!r}, "
                             f"{command!r}")
        inv.reset(command)
        f0 = inv.step(feedback)
        super().reset(feedback, command - f0, magnitude)
        self._last_u = command

    def step(self, reference: float, feedback: float, feedforward: float | None = None,
             magnitude: float | None = None) -> float:
        """One tick: ``Inv[reference]`` plus the feedback correction (see the class)."""
        if feedforward is None:
            if not math.isfinite(reference):
                raise ValueError(f"reference must be finite, got {reference!r}")
            feedforward = self.inverse.step(reference)
        return super().step(reference, feedback, feedforward=feedforward, magnitude=magnitude)
