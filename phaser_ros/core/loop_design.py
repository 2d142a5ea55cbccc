"""The loop design procedure: structures searched, robustness on every row, objective by simulation.

:func:`phaser_ros.core.design.design_controller` runs the paper's steps 1-3
(lags, band, phaser implementation) and hands step 4 -- the loop -- to
:func:`search_loops` here.  The pieces, each tested on its own:

* :func:`margin_rows` -- one complex plant row per identified amplitude
  (identification grid and margin runs), completed to Nyquist;
* :func:`loop_delay` -- the delay the ROS loop really has;
* :func:`feedback_shape` -- the controller's feedback path for ``K = 1``
  (true integrator, roll-off, notch), in the exact discrete form the
  controller runs;
* :class:`MarginCheck` / :func:`largest_gain` -- the largest ``K`` with
  gain margin, phase margin and sensitivity peak met on *every* row;
* :func:`resonance` -- the identified resonance (centre, damping) for the
  notch;
* :func:`identified_plant` -- the identified model (fitted Preisach model and
  fitted linear dynamics) that the objective simulates;
* :func:`closed_loop_objective` -- eq. 22 ``M``, ``max |r - y|`` and the
  command's chatter over the operating grid, by simulating the loop;
* :func:`search_loops` -- all of it: structures x gains -> the best loop per mode.

Requirements and why (:class:`Requirements`)
--------------------------------------------
* gain margin >= 6 dB: the loop gain may double (actuator gain drift with
  temperature and load, a hysteresis describing function that grows with
  amplitude) before a limit cycle;
* phase margin >= 45 deg: the loop tolerates ``45 / (360 fc)`` s of extra delay
  (scheduling jitter over DDS) and settles a step with little overshoot;
* sensitivity peak ``Ms = max |1/(1+L)|`` <= 2: no frequency at which the
  loop amplifies disturbances or sensor noise more than twice (it also
  guarantees GM >= 6 dB and PM >= 29 deg against simultaneous gain and
  phase perturbations, which the two margins alone do not);
* on *every* identified amplitude row: a hysteretic plant's describing
  function depends on the amplitude, and a limit cycle of amplitude ``A``
  needs ``L_A = -1``; and, when a resonance is identified, on the same rows
  with the resonance moved by -10 % and +10 % (:func:`drifted_rows`): a
  notch tuned on the identified resonance must survive its drift with
  temperature and load;
* loop delay: the sampled loop's one period (the controller issues ``u[k]``
  from ``y[k]``; the actuator applies it at its next tick) plus the measured
  displacement -> command latency of the ROS graph (``extra_delay_s``; see
  ``tools/make_configs.py`` for how it is obtained);
* chatter ratio <= 0.02 (SMA's dead band and flat loop interior): command
  content between the reference's harmonics below 2 % of the first
  harmonic -- no hunting or limit cycle (:func:`phaser_ros.core.spectra.chatter_ratio`).

Search (:func:`search_loops`)
-----------------------------
Every candidate is ``C = K (1 + 2π fi / (s)) R(s) N(s)`` -- a true
integrator (no leak: static errors go to zero), ``R`` none or a 2nd-order
Butterworth roll-off, ``N`` none or a notch at the identified resonance --
in tandem with each phaser the mode uses (none, the fixed lead at the
nominal lag, the variable lead's angles), and each feed-forward (static
``kff``, or the inverse Preisach model).  For each shape the largest ``K``
meeting the requirements on every row (and the command-authority bound) is
found by bisection; the shapes are ranked by the loop's smallest return
difference ``min |1 + L|`` over the operating range (how strongly the loop
rejects what is left at the operating frequencies), and the best
``n_simulated`` of each mode are simulated on the identified model; the one
with the lowest objective ``M + 0.5 max |r - y|`` (eq. 22 M and the peak
tracking error, both output units; the peak counts half since for a lagged
sine ``max |r - y| ~ (π/4) M``), and chatter below the bound, wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

__all__ = [
    "Requirements",
    "Shape",
    "MarginCheck",
    "loop_delay",
    "margin_rows",
    "drifted_rows",
    "feedback_shape",
    "largest_gain",
    "resonance",
    "fit_dynamics",
    "identified_plant",
    "operating_cells",
    "closed_loop_objective",
    "search_loops",
]


@dataclass(frozen=True)
class Requirements:
    """Robustness requirements of the loop (see the module docstring for the reasons).

    Attributes
    ----------
    gain_margin_db : float
        Gain margin on every row (dB).
    phase_margin_deg : float
        Phase margin on every row (deg).
    sensitivity_peak_max : float
        ``max |1 / (1 + L)|`` on every row (factor).
    extra_delay_s : float
        Loop delay beyond the sampled loop's one period (s).
    chatter_ratio_max : float
        Largest command chatter ratio accepted in the objective's simulation.
    """

    gain_margin_db: float = 6.0
    phase_margin_deg: float = 45.0
    sensitivity_peak_max: float = 2.0
    extra_delay_s: float = 0.0
    chatter_ratio_max: float = 0.02

    def __post_init__(self) -> None:
        for name in ("gain_margin_db", "phase_margin_deg", "sensitivity_peak_max",
                     "extra_delay_s", "chatter_ratio_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"{name} must be finite, got {v!r}")
        if self.gain_margin_db < 0 or self.phase_margin_deg < 0 or self.extra_delay_s < 0:
            raise ValueError("gain_margin_db, phase_margin_deg and extra_delay_s must be >= 0, "
                             f"got {self.gain_margin_db!r}, {self.phase_margin_deg!r}, "
                             f"{self.extra_delay_s!r}")
        if self.sensitivity_peak_max <= 1.0:
            raise ValueError(f"sensitivity_peak_max must be > 1, got "
                             f"{self.sensitivity_peak_max!r}")


@dataclass(frozen=True)
class Shape:
    """A feedback structure for ``K = 1``: integral corner, roll-off, notch.

    ``integral_hz`` > 0 (a true integrator ``K 2π fi / s``); ``rolloff_hz`` 0 =
    none (else 2nd-order Butterworth); ``notch`` ``(hz, zero_damping,
    pole_damping)`` or None.
    """

    integral_hz: float
    rolloff_hz: float = 0.0
    notch: tuple[float, float, float] | None = None
    lag: tuple[float, float] | None = None

    @property
    def hf_gain(self) -> float:
        """Gain of the shape well above its corners (the lag's ``1/β``), for the authority bound."""
        return 1.0 / self.lag[1] if self.lag else 1.0

    def label(self) -> str:
        parts = [f"PI fi={self.integral_hz:.3g} Hz"]
        if self.rolloff_hz > 0:
            parts.append(f"roll-off {self.rolloff_hz:.3g} Hz")
        if self.notch is not None:
            parts.append(f"notch {self.notch[0]:.4g} Hz (ζz {self.notch[1]:.3g}, "
                         f"ζp {self.notch[2]:.3g})")
        if self.lag is not None:
            parts.append(f"lag {self.lag[0]:.3g} Hz x{self.lag[1]:g}")
        return ", ".join(parts)


# ---------------------------------------------------------------------------
# frequency-domain pieces
# ---------------------------------------------------------------------------
def loop_delay(f_hz: Any, fs_hz: float, extra_delay_s: float = 0.0) -> np.ndarray:
    """``exp(-j ω (1/fs + extra))``: the sampled loop's period plus the extra delay (s)."""
    f = np.asarray(f_hz, dtype=float)
    if not fs_hz > 0 or not extra_delay_s >= 0:
        raise ValueError(f"fs_hz must be > 0 and extra_delay_s >= 0, got {fs_hz!r}, "
                         f"{extra_delay_s!r}")
    return np.exp(-2j * np.pi * f * (1.0 / fs_hz + extra_delay_s))


def _row(f_data: np.ndarray, h: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Interpolate one measured complex row onto ``grid`` (log f); NaN outside its range."""
    order = np.argsort(f_data)
    f_data, h = f_data[order], h[order]
    lg = np.log(np.maximum(np.abs(h), 1e-12))
    ph = np.unwrap(np.angle(h))
    x, xg = np.log(f_data), np.log(grid)
    out = np.exp(np.interp(xg, x, lg) + 1j * np.interp(xg, x, ph))
    out[(grid > f_data[-1] * (1 + 1e-9)) | (grid < f_data[0] * (1 - 1e-9))] = np.nan
    return out


def margin_rows(responses: Sequence[Any], grid: Any) -> tuple[list[np.ndarray], list[float]]:
    """One plant row per identified amplitude of every response, on ``grid``.

    Parameters
    ----------
    responses : sequence of FrequencyResponse
        The identification grid (in band) and the margin runs (to Nyquist).
    grid : array_like
        Increasing frequencies (Hz).

    Returns
    -------
    rows, amplitudes : list of complex ndarray, list of float
        A row is the measured response where measured.  A margin run (a row
        reaching the highest measured frequency) starting above the lowest
        measured frequency is completed below by the in-band row nearest in
        amplitude (interpolated in log f across any gap); a row measured only
        in band follows, above its highest frequency, the completed margin run
        nearest in amplitude, scaled to join it continuously -- so it sees the
        resonance too.  Below its first frequency a row holds its first value
        (the quasistatic range).

    Raises
    ------
    ValueError
        No response.
    """
    g = np.asarray(grid, dtype=float)
    if not responses:
        raise ValueError("margin_rows needs at least one response")
    raw = []
    for resp in responses:
        f = np.asarray(resp.frequencies_hz, dtype=float)
        gain = np.atleast_2d(np.asarray(resp.gain, dtype=float))
        ph = np.atleast_2d(np.asarray(resp.phase_deg, dtype=float))
        for a, gi, pi in zip(np.atleast_1d(resp.amplitudes), gain, ph):
            raw.append((float(a), f, gi * np.exp(1j * np.radians(pi))))
    top = max(float(r[1].max()) for r in raw)
    bottom = min(float(r[1].min()) for r in raw)
    is_wide = [float(r[1].max()) >= top * (1 - 1e-9) for r in raw]

    def dist(a, b):
        return abs(math.log(max(a, 1e-12) / max(b, 1e-12)))

    def hold(row):
        known = np.flatnonzero(~np.isnan(row))
        row[: known[0]] = row[known[0]]
        row[known[-1] + 1:] = row[known[-1]]
        return row

    narrow = [r for r, w in zip(raw, is_wide) if not w]
    composite = {}
    for k, (a, f, h) in enumerate(raw):
        if not is_wide[k]:
            continue
        if f.min() > bottom * (1 + 1e-9) and narrow:
            n = min(narrow, key=lambda r: dist(r[0], a))
            lo = n[1] < f.min() * (1 - 1e-9)
            f, h = np.concatenate([n[1][lo], f]), np.concatenate([n[2][lo], h])
        composite[k] = hold(_row(f, h, g))
    rows, amps = [], []
    for k, (a, f, h) in enumerate(raw):
        if is_wide[k]:
            row = composite[k]
        else:
            row = _row(f, h, g)
            known = np.flatnonzero(~np.isnan(row))
            if known.size == 0:
                continue
            if composite:
                ref = composite[min(composite, key=lambda i: dist(raw[i][0], a))]
                jn = known[-1]
                row[jn + 1:] = ref[jn + 1:] * (row[jn] / ref[jn])
            row = hold(row)
        rows.append(row)
        amps.append(a)
    return rows, amps


def drifted_rows(rows: Sequence[np.ndarray], grid: Any, f_from_hz: float,
                 factors: Sequence[float] = (0.9, 1.1)) -> list[np.ndarray]:
    """The rows with their dynamics above ``f_from_hz`` moved in frequency by each factor.

    ``row'(f) = row(f / factor)``, joined continuously below ``f_from_hz``
    (the quasistatic range is left alone): a resonance identified at
    ``f_r`` sits at ``factor · f_r`` -- temperature and load move a mechanical
    resonance by several per cent, and a notch tuned on the identified one
    must not turn such a drift into instability.
    """
    g = np.asarray(grid, dtype=float)
    lg = np.log(g)
    out = []
    for row in rows:
        mag, ph = np.log(np.abs(row)), np.unwrap(np.angle(row))
        for k in factors:
            src = np.clip(lg - math.log(k), lg[0], lg[-1])
            new = np.exp(np.interp(src, lg, mag) + 1j * np.interp(src, lg, ph))
            below = g < f_from_hz
            j = int(np.flatnonzero(~below)[0]) if np.any(~below) else g.size - 1
            new = new * (row[j] / new[j])  # continuous at f_from_hz
            new[below] = row[below]
            out.append(new)
    return out


def feedback_shape(shape: Shape, fs_hz: float, f_hz: Any) -> np.ndarray:
    """Frequency response of the feedback path for ``K = 1`` as the controller runs it.

    ``(1 + ωi/fs / (1 - z^-1)) R(z) N(z)``: forward-Euler integrator
    (:class:`~phaser_ros.core.control.PhaserController`), Butterworth
    :class:`~phaser_ros.core.control.Rolloff`, :class:`~phaser_ros.core.control.Notch`.
    """
    from .control import Lag, Notch, Rolloff

    f = np.asarray(f_hz, dtype=float)
    zinv = np.exp(-2j * np.pi * f / fs_hz)
    c = 1.0 + 2.0 * np.pi * shape.integral_hz / fs_hz / (1.0 - zinv)
    if shape.rolloff_hz > 0:
        c = c * Rolloff(shape.rolloff_hz, fs_hz, 2).frequency_response(f)
    if shape.notch is not None:
        c = c * Notch(shape.notch[0], fs_hz, shape.notch[1], shape.notch[2]).frequency_response(f)
    if shape.lag is not None:
        c = c * Lag(shape.lag[0], fs_hz, shape.lag[1]).frequency_response(f)
    return c


class MarginCheck:
    """Margins of ``K · L1`` on a stack of rows, for any ``K`` > 0, vectorised.

    Parameters
    ----------
    loops : sequence of complex ndarray
        ``L1`` per row (``K = 1``: shape x phaser x plant row x delay) on ``f_hz``.
    f_hz : array_like
        Increasing frequencies (Hz), up to near Nyquist.
    req : Requirements

    Notes
    -----
    Scaling by ``K`` leaves the phase alone: the phase crossovers (and so the
    gain margin ``GM(K) = GM(1)/K``) are computed once; the gain crossovers
    (phase margin) and the sensitivity peak are evaluated per ``K``.
    Crossings are interpolated in ``log f`` as in
    :func:`phaser_ros.core.design.loop_margins`.
    """

    def __init__(self, loops: Sequence[np.ndarray], f_hz: Any, req: Requirements) -> None:
        L = np.asarray(np.vstack([np.asarray(x, dtype=complex) for x in loops]))
        f = np.asarray(f_hz, dtype=float)
        if L.shape[1] != f.size or not np.all(np.isfinite(L)):
            raise ValueError("loops must be finite rows on f_hz")
        self.L, self.f, self.req = L, f, req
        self.mag = np.abs(L)
        self.ph = np.unwrap(np.angle(L), axis=1)
        q = (self.ph + np.pi) / (2 * np.pi)
        k = np.floor(q)
        gm1 = math.inf
        rr, cc = np.nonzero(k[:, 1:] != k[:, :-1])
        if rr.size:
            target = np.maximum(k[rr, cc], k[rr, cc + 1])
            w = (target - q[rr, cc]) / (q[rr, cc + 1] - q[rr, cc])
            g = self.mag[rr, cc] + w * (self.mag[rr, cc + 1] - self.mag[rr, cc])
            g = g[g > 0]
            if g.size:
                gm1 = float(1.0 / g.max())
        self.gm1 = gm1
        self.k_gm = gm1 / 10.0 ** (req.gain_margin_db / 20.0)

    def margins(self, k: float) -> dict[str, float]:
        """Worst gain margin (factor), phase margin (deg), sensitivity peak at gain ``k``."""
        mag = k * self.mag
        s = np.sign(mag - 1.0)
        rr, cc = np.nonzero(s[:, :-1] * s[:, 1:] < 0)
        pm, fc = math.inf, math.nan
        if rr.size:
            w = (1.0 - mag[rr, cc]) / (mag[rr, cc + 1] - mag[rr, cc])
            phi = self.ph[rr, cc] + w * (self.ph[rr, cc + 1] - self.ph[rr, cc])
            marg = 180.0 - np.abs(np.degrees((phi + np.pi) % (2 * np.pi) - np.pi))
            i = int(np.argmin(marg))
            pm = float(marg[i])
            lf = np.log(self.f)
            fc = float(np.exp(lf[cc[i]] + w[i] * (lf[cc[i] + 1] - lf[cc[i]])))
        ms = float(np.max(1.0 / np.maximum(np.abs(1.0 + k * self.L), 1e-300)))
        return {"gain_margin": self.gm1 / k if k > 0 else math.inf, "phase_margin_deg": pm,
                "sensitivity_peak": ms, "crossover_hz": fc}

    def ok(self, k: float) -> bool:
        """All requirements met at gain ``k``."""
        if k > self.k_gm * (1 + 1e-12):
            return False
        m = self.margins(k)
        return (m["phase_margin_deg"] >= self.req.phase_margin_deg
                and m["sensitivity_peak"] <= self.req.sensitivity_peak_max)


def largest_gain(check: MarginCheck, k_max: float, iterations: int = 22) -> tuple[float, str]:
    """Largest ``K`` in ``(0, k_max]`` meeting ``check`` (bisection); ``(0, ...)`` if none.

    Returns ``(K, limit)``, ``limit`` ``'command authority'`` when ``k_max``
    itself passes, else ``'stability margins'``.  The feasible set is taken
    as an interval from 0 (true for these loops: more gain only brings the
    loop closer to -1); bisection keeps the last feasible point.
    """
    if not k_max > 0:
        raise ValueError(f"k_max must be > 0, got {k_max!r}")
    hi = min(k_max, check.k_gm)
    if hi > 0 and check.ok(hi):
        return hi, ("command authority" if hi >= k_max else "stability margins")
    lo = 0.0
    # bracket first (the answer is often decades below the bound): halve until feasible
    for _ in range(60):
        if hi <= 1e-12 * k_max:
            return 0.0, "stability margins"
        if check.ok(0.5 * hi):
            lo = 0.5 * hi
            break
        hi *= 0.5
    for _ in range(int(iterations)):
        mid = 0.5 * (lo + hi)
        if check.ok(mid):
            lo = mid
        else:
            hi = mid
    return lo, "stability margins"


def resonance(rows: Sequence[np.ndarray], grid: Any, min_peak: float = 2.0
              ) -> tuple[float, float] | None:
    """Identified resonance ``(f_r Hz, damping ζ)`` of the first row, or None.

    A resonance is a gain peak at least ``min_peak`` times (default 2: +6 dB,
    a peak that the gain margin would feel) the row's low-frequency gain;
    ``ζ`` from the peak height ``|H|max / |H(0)| = 1 / (2 ζ sqrt(1 - ζ²))``.
    """
    g = np.asarray(grid, dtype=float)
    row = np.asarray(rows[0])
    mag = np.abs(row) / abs(row[0])
    i = int(np.argmax(mag))
    peak = float(mag[i])
    if peak < min_peak or i in (0, g.size - 1):
        return None
    # parabolic refinement in log f of the peak
    y0, y1, y2 = np.log(mag[i - 1: i + 2])
    den = y0 - 2 * y1 + y2
    d = 0.5 * (y0 - y2) / den if den != 0 else 0.0
    lf = np.log(g)
    f_r = float(np.exp(lf[i] + d * (lf[i + 1] - lf[i])))
    zeta = math.sqrt(max(0.5 - 0.5 * math.sqrt(max(1.0 - 1.0 / peak ** 2, 0.0)), 1e-8))
    return f_r, zeta


# ---------------------------------------------------------------------------
# the identified model, for the objective
# ---------------------------------------------------------------------------
def fit_dynamics(row: np.ndarray, grid: Any, f_max: float) -> tuple[str, tuple | None]:
    """Linear dynamics of one (nominal) plant row, normalised by its low-frequency value.

    Candidates: none, a first-order low-pass (corner where the gain falls to
    ``1/sqrt 2``), a second-order resonance (:func:`resonance`).  The one with
    the smallest complex log error over ``grid <= f_max`` wins.

    Returns
    -------
    kind, (b, a)
        ``'none'``, ``'lowpass'`` or ``'resonance'`` and the analog ``(b, a)`` in
        rad/s (None for ``'none'``).
    """
    g = np.asarray(grid, dtype=float)
    h = np.asarray(row) / row[0]
    sel = g <= f_max
    w = 2 * np.pi * g[sel]
    hs = h[sel]
    cands: list[tuple[str, tuple | None]] = [("none", None)]
    below = np.flatnonzero(np.abs(hs) < 1 / math.sqrt(2))
    if below.size:
        j = int(below[0])
        fc = float(g[sel][j])
        cands.append(("lowpass", ([2 * np.pi * fc], [1.0, 2 * np.pi * fc])))
    res = resonance([row], g)
    if res is not None:
        wn = 2 * np.pi * res[0]
        cands.append(("resonance", ([wn * wn], [1.0, 2 * res[1] * wn, wn * wn])))

    def err(c):
        if c[1] is None:
            model = np.ones_like(hs)
        else:
            b, a = c[1]
            s = 1j * w
            model = np.polyval(b, s) / np.polyval(a, s)
        return float(np.mean(np.abs(np.log(hs / model))))

    return min(cands, key=err)


def identified_plant(model: Any, dynamics: tuple[str, tuple | None], fs_hz: float,
                     command_limits: tuple[float, float]) -> Any:
    """The identified model as a plant: fitted Preisach model and fitted dynamics.

    ``y = c + k v + H[v]`` (:class:`~phaser_ros.core.inverse.PreisachModel`)
    with the fitted dynamics (:func:`fit_dynamics`) at the input for a
    low-pass (a slow drive, e.g. SMA heating: current -> temperature ->
    strain) or at the output for a resonance (a mechanical mode), the driver
    limits as input saturation.  Returns a
    :class:`~phaser_ros.core.transducer.Transducer`.
    """
    from .transducer import Transducer

    kind, ba = dynamics
    prewarp = None
    if kind == "resonance":
        prewarp = math.sqrt(ba[1][2]) / (2 * np.pi)
        prewarp = prewarp if prewarp < 0.5 * fs_hz else None
    elif kind == "lowpass":
        prewarp = ba[1][1] / (2 * np.pi)
    return Transducer(model.operator(), linear_gain=model.linear_gain, dynamics=ba,
                      dynamics_at="input" if kind == "lowpass" else "output",
                      prewarp_hz=prewarp, fs_hz=fs_hz, input_saturation=command_limits,
                      offset=model.offset)


def operating_cells(amplitudes: Sequence[float], gains: Sequence[float],
                    frequencies_hz: Sequence[float], output_range: tuple[float, float],
                    periods: int = 3) -> tuple[list[dict], float]:
    """The objective's operating grid: a sine reference per amplitude and frequency.

    As ``phaser-ros compare``'s plan: reference amplitude ``g(A) A`` (the
    output the open-loop plant gives at input ``A``), capped at 90 % of the
    output half range, around the range's centre.  Returns ``(cells,
    centre)``; a cell is ``{reference_amplitude, frequency_hz, periods}``.
    """
    lo, hi = (float(v) for v in output_range)
    if not hi > lo:
        raise ValueError(f"output_range must satisfy lo < hi, got {output_range!r}")
    if int(periods) != periods or periods < 2:
        raise ValueError(f"periods must be an integer >= 2, got {periods!r}")
    cap = 0.9 * 0.5 * (hi - lo)
    refs = []
    for a, g in zip(amplitudes, gains):
        r = float(min(a * g, cap))
        if not any(abs(r - x) <= 1e-3 * x for x in refs):
            refs.append(r)
    cells = [dict(reference_amplitude=r, frequency_hz=float(f), periods=int(periods))
             for r in refs for f in frequencies_hz]
    return cells, 0.5 * (lo + hi)


def closed_loop_objective(make: Callable[[], Any], plant: Any, cells: Sequence[dict],
                          centre: float, fs_hz: float, chatter_cell: dict | None = None
                          ) -> dict[str, Any]:
    """Simulate the loop over the cells; eq. 22 M, max |r - y|, chatter.

    Parameters
    ----------
    make : callable
        Returns a fresh controller (``reset``/``step``).
    plant : object
        ``reset()``/``step(u)`` at ``fs_hz``.
    cells : sequence of dict
        ``reference_amplitude`` (output units), ``frequency_hz``, ``periods``;
        the first loop of each run is dropped.
    centre : float
        Reference offset (output units).
    fs_hz : float
    chatter_cell : dict, optional
        A cell (>= 5 periods) whose command's :func:`~phaser_ros.core.spectra.chatter_ratio`
        is reported.

    Returns
    -------
    dict
        ``M`` (eq. 22 mean over the cells, output units), ``M_cells``,
        ``max_error`` (output units), ``chatter_ratio`` (NaN without a
        chatter cell), ``objective`` ``M + 0.5 max_error``; ``M`` is inf if a
        run diverged.
    """
    from .control import simulate_closed_loop
    from .measures import loop_measures
    from .signals import sine
    from .spectra import chatter_ratio

    ms, err = [], 0.0
    for cell in cells:
        f, a, n = cell["frequency_hz"], cell["reference_amplitude"], cell["periods"]
        _, r = sine(a, f, n / f, fs_hz, offset=centre)
        res = simulate_closed_loop(make(), plant, r)
        y = res["y"]
        if not np.all(np.isfinite(y)):
            return dict(M=math.inf, M_cells=[], max_error=math.inf, chatter_ratio=math.nan,
                        objective=math.inf)
        p = fs_hz / f
        first = 1.5 * p - 2
        loops = [lp for lp in loop_measures(r, y, fs_hz) if lp.start >= first]
        if not loops:
            raise ValueError(f"no whole loop after the first in the cell {cell!r}")
        ms.append(float(np.mean([lp.M for lp in loops])))
        err = max(err, max(float(np.max(np.abs(r[lp.start:lp.end + 1] - y[lp.start:lp.end + 1])))
                           for lp in loops))
    chat = math.nan
    if chatter_cell is not None:
        f, a, n = (chatter_cell["frequency_hz"], chatter_cell["reference_amplitude"],
                   chatter_cell["periods"])
        _, r = sine(a, f, n / f, fs_hz, offset=centre)
        chat = chatter_ratio(simulate_closed_loop(make(), plant, r)["u"], fs_hz, f)
    m = float(np.mean(ms))
    return dict(M=m, M_cells=ms, max_error=err, chatter_ratio=chat, objective=m + 0.5 * err)


# ---------------------------------------------------------------------------
# the search
# ---------------------------------------------------------------------------
@dataclass
class LoopChoice:
    """One designed loop: shape, gain, margins, and (when simulated) its objective."""

    shape: Shape
    loop_gain: float
    limit: str
    margins: dict[str, float]
    score: float
    objective: dict[str, Any] = field(default_factory=dict)


#: the optional elements of a structure the search may add to the PI
ELEMENTS = ("rolloff", "notch", "lag")


def shapes_for(f_op_hi: float, band_hi: float, fs_hz: float,
               res: tuple[float, float] | None, n_integral: int = 5,
               elements: Sequence[str] = ELEMENTS) -> list[Shape]:
    """The candidate structures (the reason for each range is in the comments).

    ``elements``: which of :data:`ELEMENTS` may be added to the PI (e.g.
    ``('rolloff',)`` for the paper's loop of Fig. 9 with integral action).
    """
    bad = set(elements) - set(ELEMENTS)
    if bad:
        raise ValueError(f"unknown structure elements {sorted(bad)}; choose from {ELEMENTS}")
    # integral corner: from 2x the highest operating frequency (the loop is
    # integral-dominated at the operating frequencies) up to fs/8 (beyond, the
    # integrator alone crosses over where one period of delay costs > 45 deg)
    fis = np.geomspace(2.0 * f_op_hi, fs_hz / 8.0, n_integral)
    # roll-off: none, or from 3x the band edge (keeps the phaser's band free of
    # its lag) to 0.4 fs (still a filter below Nyquist)
    lo_r = max(3.0 * band_hi, 10.0 * f_op_hi)
    rolloffs = [0.0] + ([float(v) for v in np.geomspace(lo_r, 0.4 * fs_hz, 3)]
                        if lo_r < 0.4 * fs_hz and "rolloff" in elements else [])
    notches: list[tuple[float, float, float] | None] = [None]
    if res is not None and res[0] < 0.5 * fs_hz and "notch" in elements:
        f_r, z = res
        # zeros at the identified damping (cancels the peak) or 3x wider (a
        # resonance that drifts by 10 % stays inside the notch); poles at
        # damping 1 (a broad notch: its phase lag below f_r stays small)
        for zz in (z, 3.0 * z):
            if zz < 1.0:
                notches.append((float(f_r), float(zz), 1.0))
    # lag compensator: none, or its zero between 2x the highest operating
    # frequency and fs/50 (well below any crossover the delay allows), boost
    # 10 or 100 (the operating frequencies see up to that much more loop gain)
    lags: list[tuple[float, float] | None] = [None]
    hi_l = fs_hz / 50.0
    if hi_l > 2.0 * f_op_hi and "lag" in elements:
        for fz in np.geomspace(2.0 * f_op_hi, hi_l, 3):
            for beta in (10.0, 100.0):
                lags.append((float(fz), beta))
    return [Shape(float(fi), float(ro), nt, lg) for fi in fis for ro in rolloffs
            for nt in notches for lg in lags]


def stable_gains(shapes: Sequence[Shape], plant_loops: Sequence[np.ndarray],
                 phasers: Sequence[np.ndarray], grid: np.ndarray, fs_hz: float,
                 req: Requirements, k_cap: float = 1e9) -> list[tuple[float, dict]]:
    """Per shape: the largest ``K`` the margins allow on every row x phaser, and its margins.

    The feasible gains form an interval ``[0, K]`` (more gain only brings the
    loop nearer -1), so a mode's command-authority bound is applied afterwards
    by :func:`rank_shapes` as ``min(K, bound)`` -- one margin search serves
    every mode with the same phasers.
    """
    out = []
    for shape in shapes:
        c = feedback_shape(shape, fs_hz, grid)
        check = MarginCheck([c * ph * row for ph in phasers for row in plant_loops], grid, req)
        k, _ = largest_gain(check, k_cap)
        out.append((k, check))
    return out


def rank_shapes(shapes: Sequence[Shape], stable: Sequence[tuple[float, Any]],
                nominal: np.ndarray, grid: np.ndarray, op: np.ndarray, fs_hz: float,
                k_max: float) -> list[LoopChoice]:
    """Shapes with their gain (margins and authority), best score first.

    ``stable``: :func:`stable_gains` output; ``k_max``: the command-authority
    bound on the proportional gain (divided by the shape's high-frequency
    gain); ``nominal``: the nominal plant row x delay x nominal phaser, for
    the score ``min |1 + L|`` over the operating mask ``op``.
    """
    out = []
    for shape, (k_stab, check) in zip(shapes, stable):
        bound = k_max / shape.hf_gain
        k, limit = (bound, "command authority") if bound < k_stab else (k_stab,
                                                                         "stability margins")
        if k <= 0:
            continue
        c = feedback_shape(shape, fs_hz, grid)
        score = float(np.min(np.abs(1.0 + k * c[op] * nominal[op])))
        out.append(LoopChoice(shape, k, limit, check.margins(k), score))
    out.sort(key=lambda ch: -ch.score)
    return out


def search_loops(modes: dict[str, Callable[[LoopChoice], Any]],
                 ranked: dict[str, list[LoopChoice]],
                 evaluate: Callable[[Any], dict] | None, req: Requirements,
                 n_simulated: int = 4, log: Callable[[str], None] | None = None
                 ) -> dict[str, LoopChoice]:
    """Pick the best loop per mode: the top ``n_simulated`` ranked shapes, simulated.

    Parameters
    ----------
    modes : dict
        mode -> ``build(choice)`` returning a controller factory's argument
        (a :class:`~phaser_ros.core.design.ControllerConfig`) for ``evaluate``.
    ranked : dict
        mode -> :func:`rank_shapes` output.
    evaluate : callable or None
        ``evaluate(config) -> closed_loop_objective dict``; None: the best
        score wins (frequency domain only).
    """
    best: dict[str, LoopChoice] = {}
    for mode, build in modes.items():
        cands = ranked[mode][: max(1, n_simulated)] if evaluate else ranked[mode][:1]
        if not cands:
            raise ValueError(f"no loop meets the requirements for mode {mode!r}")
        chosen = None
        for ch in cands:
            if evaluate is not None:
                ch.objective = evaluate(build(ch))
                chat = ch.objective.get("chatter_ratio", math.nan)
                bad = math.isfinite(chat) and chat > req.chatter_ratio_max
                if log:
                    log(f"{mode}: {ch.shape.label()}, K {ch.loop_gain:.4g}: M "
                        f"{ch.objective['M']:.5g}, max|r-y| {ch.objective['max_error']:.4g}, "
                        f"chatter {chat:.3g}{' (refused)' if bad else ''}")
                if bad:
                    continue
                if chosen is None or ch.objective["objective"] < chosen.objective["objective"]:
                    chosen = ch
            elif chosen is None:
                chosen = ch
        if chosen is None:
            raise ValueError(f"mode {mode!r}: every candidate loop chatters (chatter ratio > "
                             f"{req.chatter_ratio_max})")
        best[mode] = chosen
    return best
