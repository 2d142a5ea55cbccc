#!/usr/bin/env python3
"""Oracle bound on any phaser feed-forward for ``phaser-ros compare`` (issue 11).

A phaser (fixed, variable, any ``phi(A)``, any ``gain(A)``) on the
feed-forward is a linear filter of the reference, its angle and gain
scheduled on the reference amplitude.  On one compare cell the reference is
periodic with a constant amplitude, so whatever the schedule the feed-forward
can only scale and rotate each harmonic the reference already has (and its
mean).  The oracle:

1. ``u*`` = the command that makes the TRUE plant (the simulated preset, not
   the identified model) output the reference exactly, sample by sample
   (:func:`ideal_feedforward`: a monotone root per sample on the plant's own
   state -- dead band, thermal low-pass, Preisach and saturations included);
2. its least-squares projection on what a linear filter of ``r`` can make:
   per harmonic of one period, ``H_k R_k`` with ``H_k`` free is nearest to
   ``U*_k`` at ``H_k = U*_k / R_k``; harmonics absent from ``r`` are lost
   (:func:`project_on_reference`; for a sine: mean + fundamental of ``u*``);
3. run as the explicit feed-forward of the shipped loop (compare's ``pi``
   row: ``u = ff + R[K(e + I)]``, the same loop, so the same margins) on the
   same cells, and eq. 22 M measured as compare does;
4. ``--optimise``: the sine feed-forward (mean, gain, phase) tuned per cell
   on M itself from the projection, under ``max |r - y|`` no worse than the
   shipped row's on that cell (:func:`tune_sine_feedforward`; without that
   constraint a feed-forward dozens of times too large flattens the loop in
   the plant's saturation: small M, no tracking): the best any linear
   feed-forward of a sine does with that loop.

The full ``u*`` as feed-forward is the sanity check (M ~ 0).  The bound holds
for a schedule that is constant over a cell's steady state (the shipped
estimators: the magnitude of the reference, held between reversals); a
phaser rescheduled within a period is no longer a linear filter.

``--gain-factors``, ``--shapes``, ``--rows``: the same oracle with stronger
loops (the shipped one's K scaled, margins reported), the design
procedure's other structures at their margin-limited K, or another compare
row's loop (its phaser on the feedback).

Run (heavy: identification + design as compare, ~2 min, then the cells;
``--optimise --scan`` ~8 min)::

    flock /tmp/phaser-heavy.lock .venv/bin/python tools/sma_phaser_bound.py \
        --compare --optimise --scan --gain-factors 1.5,1.75,2 --shapes 4 --json out.json
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

# ---------------------------------------------------------------------------
# 1. inverse of the true plant
# ---------------------------------------------------------------------------


def _hysteresis_inverse(op: Any, k_lin: float, targets: np.ndarray, xtol: float = 1e-13
                        ) -> np.ndarray:
    """Drive ``v`` per sample with ``op.step(v) + k_lin v == target`` (op's state carries on).

    The branch from the current state is nondecreasing in ``v`` (strictly with
    ``k_lin > 0``); its root is found on a copy of the operator's turning-point
    stack (Brent), then the operator is stepped there.
    """
    from scipy.optimize import brentq

    lo, hi = op.u_min - 100.0, op.u_max + 100.0
    v = np.empty(targets.size)
    step = op.step
    for j, target in enumerate(targets.tolist()):
        st = (list(op._pts), list(op._cum), op._dir, op._u, op._y)

        def g(x, st=st, target=target):
            out = step(x) + k_lin * x - target
            op._pts, op._cum = list(st[0]), list(st[1])
            op._dir, op._u, op._y = st[2], st[3], st[4]
            return out

        g_lo, g_hi = g(lo), g(hi)
        x = lo if g_lo >= 0.0 else (hi if g_hi <= 0.0 else
                                    brentq(g, lo, hi, xtol=xtol, maxiter=200))
        step(x)
        v[j] = x
    return v


def ideal_feedforward(plant: Any, r: Any, steady_from: int | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Command ``ff`` with which the plant, in :func:`simulate_closed_loop`'s timing, outputs ``r``.

    The loop reads ``y[k]``, issues ``u[k]``, and the plant's next step gives
    ``y[k+1]``; ``y[0]`` is the plant's output under ``u = 0`` after
    ``reset()``.  So ``ff[k]`` is the command of the step that must output
    ``r[k+1]``.  For a noise-free :class:`~phaser_ros.core.transducer.Transducer`
    with its dynamics at the input (the ``sma`` chain: input saturation ->
    dead band -> ``D(z)`` -> Preisach + linear branch -> output saturation):

    * the drive ``v*`` after ``D`` from the Preisach + linear branch, sample by
      sample on the plant's own operator (exact: the branch is monotone);
    * ``w* = D^-1[v*]`` (from rest); a Tustin ``D`` has a zero at ``z = -1``,
      so its inverse has a free undamped alternating mode ``c (-1)^k`` that
      ``D`` does not pass: ``c`` is chosen to remove the alternation over
      ``[steady_from, end)`` (default the last half of the record) -- the
      smooth inverse;
    * ``u* = w* + sign(w*) dead_band``, clipped at the input saturation
      (only the start-up jump to the first reference sample needs more).

    Returns ``(ff, y)``: ``ff[-1]`` repeats ``ff[-2]``; ``y`` the plant's
    output under ``ff`` in that timing (``y[k] == r[k]`` to rounding once the
    clipped start-up has died out).
    """
    from scipy import signal as sig

    if getattr(plant, "noise_std", 0.0):
        raise ValueError("ideal_feedforward needs a noise-free plant")
    if plant.dynamics_at != "input" or plant._lin is not None or plant.hysteresis is None:
        raise ValueError("ideal_feedforward handles the chain dead band -> D(s) -> "
                         "Preisach + linear gain (dynamics at the input, no linear filter)")
    r = np.asarray(r, dtype=float)
    n = r.size
    plant.reset()
    y0 = plant.step(0.0)  # the loop's y[0]: drive 0 (dead band), D at rest
    if plant.output_saturation is not None:
        olo, ohi = plant.output_saturation
        if np.any(r[1:] - plant.offset <= olo) or np.any(r[1:] - plant.offset >= ohi):
            raise ValueError("reference outside the plant's output saturation")
    op = plant.hysteresis
    v = np.empty(n)
    v[0] = 0.0
    v[1:] = _hysteresis_inverse(op, plant.linear_gain, r[1:] - plant.offset)
    if plant._dyn is not None:
        b, a = np.asarray(plant._dyn.b_np), np.asarray(plant._dyn.a_np)
        w = sig.lfilter(a, b, v)  # from rest (v = w = 0 before)
        if abs(np.polyval(b, -1.0)) < 1e-9 * np.sum(np.abs(b)):
            alt = (-1.0) ** np.arange(n)
            k0 = n // 2 if steady_from is None else int(steady_from)
            w = w - alt * float(np.mean(w[k0:] * alt[k0:]))
    else:
        w = v
    d = plant.dead_band
    u = np.where(w > 0, w + d, np.where(w < 0, w - d, 0.0))
    if plant.input_saturation is not None:
        u = np.clip(u, *plant.input_saturation)
    ff = np.empty(n)
    ff[:-1] = u[1:]
    ff[-1] = ff[-2] if n > 1 else 0.0
    plant.reset()
    y = np.empty(n)
    y[0] = y0
    y[0] = plant.step(0.0)
    y[1:] = plant.simulate(ff[:-1])
    return ff, y


# ---------------------------------------------------------------------------
# 2. projection on what a linear filter of r can produce
# ---------------------------------------------------------------------------


def project_on_reference(u: Any, r: Any, start: int, period: int, rel_tol: float = 1e-9
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares nearest ``H[r]`` to ``u`` over one period, ``H`` any linear filter.

    ``u`` and ``r`` are taken on ``[start, start + period)`` (one period of a
    ``period``-periodic reference, samples).  Per DFT bin, ``H_k R_k`` is
    nearest to ``U_k`` at ``H_k = U_k / R_k``; bins where ``|R_k| <=
    rel_tol * max |R|`` (harmonics the reference lacks) cannot be made.
    Returns ``(u_lin, h)``: ``u_lin`` the projection extended periodically over
    the whole record (aligned with ``start``), ``h`` the complex ``H_k`` per
    bin (0 where not made).
    """
    u = np.asarray(u, dtype=float)
    r = np.asarray(r, dtype=float)
    start, period = int(start), int(period)
    if period < 2 or start < 0 or start + period > min(u.size, r.size):
        raise ValueError(f"window [{start}, {start + period}) outside the record")
    U = np.fft.rfft(u[start:start + period])
    R = np.fft.rfft(r[start:start + period])
    keep = np.abs(R) > rel_tol * np.max(np.abs(R))
    h = np.zeros_like(U)
    h[keep] = U[keep] / R[keep]
    one = np.fft.irfft(np.where(keep, U, 0.0), n=period)
    idx = (np.arange(u.size) - start) % period
    return one[idx], h


def sine_feedforward(n: int, period: int, start: int, mean: float, c: float, s: float
                     ) -> np.ndarray:
    """``mean + c cos(2 pi (k - start)/period) + s sin(...)`` over ``n`` samples."""
    th = 2.0 * np.pi * (np.arange(n) - start) / period
    return mean + c * np.cos(th) + s * np.sin(th)


def fundamental(u: np.ndarray, start: int, period: int) -> tuple[float, float, float]:
    """(mean, cos, sin) amplitudes of ``u`` over one period from ``start``."""
    th = 2.0 * np.pi * np.arange(period) / period
    w = u[start:start + period]
    return (float(np.mean(w)), float(2.0 * np.mean(w * np.cos(th))),
            float(2.0 * np.mean(w * np.sin(th))))


# ---------------------------------------------------------------------------
# 3. the loop with an explicit feed-forward, measured as compare does
# ---------------------------------------------------------------------------


def share_after_reversals(r: np.ndarray, y: np.ndarray, fs: float, lp: Any, window_s: float,
                          n: int = 100) -> dict[str, float]:
    """Eq. 21 ``M`` of one loop recomputed (linear interpolation) and the share of its sum
    from the pairs with a point within ``window_s`` after a reversal.

    ``a_i`` (ascending, fraction ``i/n`` after the minimum) pairs with
    ``d_{n-i}`` (``i/n`` before it): ``a_i`` lies within ``window_s`` after the
    minimum when ``i/n T_a < window_s``; ``d_{n-i}`` within ``window_s`` after
    the opening maximum when ``(1 - i/n) T_d < window_s``.
    """
    t = np.arange(r.size) / fs
    i = np.arange(1, n + 1) / n
    ta = lp.t_turn_s + i * (lp.t_end_s - lp.t_turn_s)
    td = lp.t_start_s + (1.0 - i) * (lp.t_turn_s - lp.t_start_s)
    d = np.hypot(np.interp(ta, t, r) - np.interp(td, t, r),
                 np.interp(ta, t, y) - np.interp(td, t, y))
    near = (i * (lp.t_end_s - lp.t_turn_s) < window_s) | (
        (1.0 - i) * (lp.t_turn_s - lp.t_start_s) < window_s)
    return dict(M_linear=float(np.mean(d)), share=float(np.sum(d[near]) / max(np.sum(d), 1e-300)),
                time_share=float(np.mean(near)))


def run_with_feedforward(controller: Any, plant: Any, r: np.ndarray, ff: np.ndarray | None,
                         fs: float, f_hz: float, window_s: float = 1.5) -> dict[str, Any]:
    """One compare cell with ``ff`` as the explicit feed-forward (None: the row's own ``kff r``)."""
    from phaser_ros.core.control import simulate_closed_loop
    from phaser_ros.core.measures import loop_measures, loops_summary

    res = simulate_closed_loop(controller, plant, r, feedforward=ff)
    p = fs / f_hz
    first = 0.5 * p + p - 2  # compare.run_cell: loops starting after the first whole period
    out = loops_summary(r, res["y"], fs, lambda lp: lp.start >= first)
    loops = [lp for lp in loop_measures(r, res["y"], fs) if lp.start >= first]
    if loops and np.all(np.isfinite(res["y"])):
        sh = [share_after_reversals(r, res["y"], fs, lp, window_s) for lp in loops]
        out["share_after_reversals"] = float(np.mean([s["share"] for s in sh]))
        out["time_share_after_reversals"] = float(np.mean([s["time_share"] for s in sh]))
        out["M_linear_interp"] = float(np.mean([s["M_linear"] for s in sh]))
        e = r - res["y"]
        seg = slice(loops[0].start, loops[-1].end + 1)
        k = int(np.argmax(np.abs(e[seg]))) + loops[0].start
        before = [tt for lp in loops for tt in (lp.t_start_s, lp.t_turn_s, lp.t_end_s)
                  if tt <= k / fs]
        out["peak_error"] = float(abs(e[k]))
        out["peak_error_s_after_reversal"] = float(k / fs - max(before)) if before else math.nan
    out["_y"] = res["y"]
    out["_u"] = res["u"]
    return out


def _clean(d: dict) -> dict:
    return {k: v for k, v in d.items() if not k.startswith("_")}


def tune_sine_feedforward(make_controller, plant: Any, r: np.ndarray, fs: float, f_hz: float,
                          start: int, period: int, x0: Sequence[float], cap: float,
                          evals: int = 60,
                          gains: Sequence[float] = tuple(np.geomspace(0.5, 2.5, 9)),
                          shifts_deg: Sequence[float] = tuple(np.linspace(-60.0, 60.0, 9))
                          ) -> dict[str, Any]:
    """The best sine feed-forward ``mean + g A0 cos(theta + phi0 + dphi)`` for M on one cell,
    with ``max |r - y| <= cap`` (a feed-forward that drives the plant into saturation can
    flatten the loop -- small M -- without tracking: refused).

    ``x0`` = (mean, cos, sin) of the projection (``A0``, ``phi0``).  A grid over
    ``g`` x ``dphi`` at the projection's mean, then Nelder-Mead on (mean, g, dphi)
    from the best grid point; cost ``M + 10 max(0, max|r-y| - cap)``.  Returns the
    best run's measures with ``mean_gain_shift`` (``g`` relative to the projection,
    ``dphi`` in deg, positive = more lead), ``evaluations``, the smallest M
    seen without the constraint (``unconstrained``, with its max error), the
    lowest ``M + 0.5 max|r-y|`` seen (``best_objective``) and ``pareto``: the
    least M seen at each max error or less.
    """
    from scipy.optimize import minimize

    m0, c0, s0 = (float(v) for v in x0)
    a0, ph0 = math.hypot(c0, s0), math.atan2(-s0, c0)
    n = r.size
    seen: dict = {}

    def run(mean, g, dphi_deg):
        key = (round(mean, 10), round(g, 10), round(dphi_deg, 8))
        if key not in seen:
            ph = ph0 + math.radians(dphi_deg)
            ff = sine_feedforward(n, period, start, mean, g * a0 * math.cos(ph),
                                  -g * a0 * math.sin(ph))
            res = run_with_feedforward(make_controller(), plant, r, ff, fs, f_hz)
            seen[key] = (res["M"], res["max_error"])
        return seen[key]

    def cost(x):
        m, e = run(*x)
        if not (math.isfinite(m) and math.isfinite(e)):
            return 1e9
        return m + 10.0 * max(0.0, e - cap)

    grid = [(m0, float(g), float(d)) for g in gains for d in shifts_deg]
    best = min(grid, key=cost)
    res = minimize(lambda z: cost((best[0] + 0.05 * z[0], best[1] * math.exp(0.2 * z[1]),
                                   best[2] + 10.0 * z[2])),
                   np.zeros(3), method="Nelder-Mead",
                   options=dict(maxfev=int(evals), xatol=1e-3, fatol=1e-7,
                                initial_simplex=np.vstack([np.zeros(3), np.eye(3)])))
    z = res.x
    x = (best[0] + 0.05 * z[0], best[1] * math.exp(0.2 * z[1]), best[2] + 10.0 * z[2])
    if cost(x) > cost(best):
        x = best
    ph = ph0 + math.radians(x[2])
    out = run_with_feedforward(make_controller(), plant, r,
                               sine_feedforward(n, period, start, x[0], x[1] * a0 * math.cos(ph),
                                                -x[1] * a0 * math.sin(ph)), fs, f_hz)
    out["mean_gain_shift"] = [float(v) for v in x]
    out["projection_mean_amplitude_phase_deg"] = [m0, a0, math.degrees(ph0)]
    out["cap_max_error"] = float(cap)
    out["evaluations"] = len(seen)
    free = min(seen.items(), key=lambda kv: kv[1][0] if math.isfinite(kv[1][0]) else math.inf)
    out["unconstrained"] = dict(mean_gain_shift=list(free[0]), M=free[1][0], max_error=free[1][1])
    # the trade-off: the least M seen at each max |r - y| or less
    front, m_run = [], math.inf
    for key, (m, e) in sorted(seen.items(), key=lambda kv: kv[1][1]):
        if math.isfinite(m) and m < m_run:
            m_run = m
            front.append(dict(max_error=e, M=m, mean_gain_shift=list(key)))
    out["pareto"] = front
    obj = min(seen.items(), key=lambda kv: kv[1][0] + 0.5 * kv[1][1])
    out["best_objective"] = dict(mean_gain_shift=list(obj[0]), M=obj[1][0], max_error=obj[1][1],
                                 objective=obj[1][0] + 0.5 * obj[1][1])
    return out


#: ideal feed-forwards computed so far, per cell (the plant is the same throughout a run)
_INVERSES: dict = {}


def oracle_cells(plant: Any, make_controller, plan: Any, *, optimise: bool = False,
                 optimise_evals: int = 80, progress=None, wide: bool = False) -> list[dict]:
    """Per grid cell: the loop with its own ``kff r``, the projected oracle, the full ``u*``,
    and (``optimise``) the best sine feed-forward found from the projection
    (:func:`tune_sine_feedforward`; ``wide``: its wide grid on the cells at the
    plan's highest frequency, where M is)."""
    from phaser_ros.core.signals import sine

    fs = plan.fs_hz
    f_top = max(c["frequency_hz"] for c in plan.cells)
    out = []
    for cell in plan.cells:
        f, a_ref, n_per = cell["frequency_hz"], cell["reference_amplitude"], cell["periods"]
        _, r = sine(a_ref, f, n_per / f, fs, offset=plan.centre)
        p = int(round(fs / f))
        t0 = time.perf_counter()
        key = (f, a_ref, n_per, plan.centre, fs)
        if key not in _INVERSES:
            _INVERSES[key] = ideal_feedforward(plant, r)
        ff_full, y_open = _INVERSES[key]
        start = r.size - 1 - p  # the last whole period (steady state)
        ff_lin, h = project_on_reference(ff_full, r, start, p)
        row = dict(cell, inverse_s=time.perf_counter() - t0,
                   open_loop_max_error=float(np.max(np.abs(y_open[1:] - r[1:]))),
                   u_star_periodic_error=float(np.max(np.abs(ff_full[start - p:start]
                                                             - ff_full[start:start + p]))),
                   u_star_range=[float(ff_full[start:].min()), float(ff_full[start:].max())])
        mean, c, s = fundamental(ff_full, start, p)
        row["fundamental"] = dict(mean=mean, amplitude=math.hypot(c, s),
                                  phase_deg=math.degrees(math.atan2(-s, c)))
        # the share of u*'s power (about its mean) that a linear filter can make
        wv = ff_full[start:start + p] - mean
        row["u_star_fundamental_power_share"] = float((c * c + s * s) / 2 / np.mean(wv * wv))
        for name, ff in (("own_feedforward", None), ("oracle_linear", ff_lin),
                         ("oracle_full", ff_full)):
            row[name] = run_with_feedforward(make_controller(), plant, r, ff, fs, f)
        if optimise:
            row["oracle_linear_tuned"] = tune_sine_feedforward(
                make_controller, plant, r, fs, f, start, p, fundamental(ff_lin, start, p),
                cap=row["own_feedforward"]["max_error"], evals=optimise_evals,
                **(dict(gains=tuple(np.geomspace(0.5, 50.0, 31)),
                        shifts_deg=tuple(np.linspace(-90.0, 90.0, 31)))
                   if wide and f >= f_top else {}))
        if progress:
            progress(f"A={cell['amplitude']:g} ref {a_ref:.4g} f={f:g} Hz: own "
                     f"{row['own_feedforward']['M']:.5f}, oracle linear "
                     f"{row['oracle_linear']['M']:.5f}, full u* {row['oracle_full']['M']:.3g}"
                     + (f", tuned {row['oracle_linear_tuned']['M']:.5f}" if optimise else "")
                     + f" ({time.perf_counter() - t0:.0f} s)")
        out.append(row)
    return out


def summary(cells: Sequence[dict]) -> dict[str, float]:
    """Eq. 22 mean over the grid per variant."""
    from phaser_ros.core.measures import plan_summary

    names = [k for k in ("own_feedforward", "oracle_linear", "oracle_full", "oracle_linear_tuned")
             if all(k in c for c in cells)]
    return {k: plan_summary([c[k]["M"] for c in cells]) for k in names}


# ---------------------------------------------------------------------------
# stronger loops: margins of a (gain_only) loop on the identified rows
# ---------------------------------------------------------------------------


def loop_margins(config: Any, ident: Any, loop_gain: float | None = None) -> dict[str, float]:
    """GM (dB), PM (deg), Ms of ``config``'s feedback (no phaser) on every identified row,
    behind the ROS loop's delay, as the design procedure checks them."""
    from phaser_ros.core import loop_design as ld
    from phaser_ros.core.actuator_id import ROS_EXTRA_DELAY_S

    fs = config.rate_hz
    f1 = float(config.band_hz[0])
    f_lo = float(min(ident.plan.design.get("operating_hz", (f1,))))
    grid = np.geomspace(min(f1, f_lo) / 3.0, 0.499 * fs, 500)
    resp = [ident.response] + ([ident.loop_response] if ident.loop_response is not None else [])
    rows, _ = ld.margin_rows(resp, grid)
    delay = ld.loop_delay(grid, fs, ROS_EXTRA_DELAY_S)
    shape = ld.Shape(config.integral_hz, config.rolloff_hz,
                     (config.notch_hz, config.notch_zero_damping, config.notch_pole_damping)
                     if config.notch_hz > 0 else None,
                     (config.lag_hz, config.lag_ratio) if config.lag_hz > 0 else None)
    c = ld.feedback_shape(shape, fs, grid)
    check = ld.MarginCheck([c * row * delay for row in rows], grid, ld.Requirements())
    m = check.margins(config.loop_gain if loop_gain is None else loop_gain)
    return dict(GM_dB=20 * math.log10(m["gain_margin"]) if math.isfinite(m["gain_margin"])
                else math.inf, PM_deg=m["phase_margin_deg"], Ms=m["sensitivity_peak"],
                crossover_hz=m["crossover_hz"])


def margin_limited_shapes(config: Any, ident: Any, f_op_hi: float, top: int = 4,
                          at_hz: float | None = None) -> list[tuple[Any, float]]:
    """The design procedure's candidate structures without phaser, each at the largest ``K``
    meeting GM >= 6 dB, PM >= 45 deg, Ms <= 2 on every identified row (behind the ROS
    loop's delay), best ``top`` by the loop gain ``K |C|`` at ``at_hz`` (default
    ``f_op_hi``): ``[(Shape, K), ...]``."""
    from phaser_ros.core import loop_design as ld
    from phaser_ros.core.actuator_id import ROS_EXTRA_DELAY_S

    fs = config.rate_hz
    f1, f2 = (float(v) for v in config.band_hz)
    f_lo = float(min(ident.plan.design.get("operating_hz", (f1,))))
    grid = np.geomspace(min(f1, f_lo) / 3.0, 0.499 * fs, 500)
    resp = [ident.response] + ([ident.loop_response] if ident.loop_response is not None else [])
    rows, _ = ld.margin_rows(resp, grid)
    delay = ld.loop_delay(grid, fs, ROS_EXTRA_DELAY_S)
    shapes = ld.shapes_for(f_op_hi, f2, fs, None)
    stable = ld.stable_gains(shapes, [row * delay for row in rows],
                             [np.ones_like(grid, dtype=complex)], grid, fs,
                             ld.Requirements(extra_delay_s=ROS_EXTRA_DELAY_S))
    f0 = f_op_hi if at_hz is None else at_hz
    scored = []
    for sh, (k, _) in zip(shapes, stable):
        if k > 0:
            scored.append((float(k * abs(ld.feedback_shape(sh, fs, [f0])[0])), sh, k))
    scored.sort(key=lambda t: -t[0])
    return [(sh, k) for _, sh, k in scored[:top]]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="sma")
    p.add_argument("--json", metavar="FILE")
    p.add_argument("--optimise", action="store_true",
                   help="also tune the sine feed-forward per cell on M (Nelder-Mead)")
    p.add_argument("--evals", type=int, default=80)
    p.add_argument("--gain-factors", default="",
                   help="comma list: also run the oracle with the pi loop's K times each")
    p.add_argument("--shapes", type=int, default=0,
                   help="also run the oracle on the N margin-limited structures with the most "
                        "loop gain at the highest test frequency")
    p.add_argument("--setup-cache", metavar="FILE",
                   help="pickle of compare.prepare's result: read it if it exists, else write it")
    p.add_argument("--scan", action="store_true",
                   help="with --optimise: a wide gain x lead grid first (gains 0.5-50, leads "
                        "+-90 deg) instead of 0.5-2.5 x +-60 deg")
    p.add_argument("--rows", default="",
                   help="comma list of compare rows (e.g. fixed,variable): also run the oracle "
                        "(projection) with each row's own loop, its phaser on the feedback")
    p.add_argument("--compare", action="store_true",
                   help="also run compare's pi/feedforward_variable/inverse_preisach rows")
    args = p.parse_args(argv)

    from phaser_ros.apps.compare import make_row_controller, prepare, run_comparison

    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    if args.setup_cache and Path(args.setup_cache).exists():
        with open(args.setup_cache, "rb") as fh:
            setup = pickle.load(fh)
        log(f"setup (identification, designs, plan) from {args.setup_cache}")
    else:
        setup = prepare(args.preset, log=log)
        if args.setup_cache:
            with open(args.setup_cache, "wb") as fh:
                pickle.dump(setup, fh)
    cfg, plan, plant, model = setup["config"], setup["plan"], setup["plant"], setup["model"]
    pi_cfg = cfg["pi"]
    out: dict[str, Any] = dict(preset=args.preset, pi_structure=pi_cfg.notes.get("structure"),
                               pi_loop_gain=pi_cfg.loop_gain,
                               pi_feedforward_gain=pi_cfg.feedforward_gain,
                               cells_plan=list(plan.cells), centre=plan.centre)
    ident = setup.get("identification")
    if ident is not None:
        out["pi_margins"] = loop_margins(pi_cfg, ident)
    if args.compare:
        res = run_comparison(plant, cfg, model, plan,
                             controllers=("pi", "feedforward_variable", "inverse_preisach"),
                             with_cost=False)
        out["compare"] = {c["name"]: c["M"] for c in res["controllers"]}
        out["compare_cells"] = [{n: row[n]["M"] for n in ("pi", "feedforward_variable",
                                                          "inverse_preisach")}
                                for row in res["cells"]]
        log(f"compare rows: {out['compare']}")

    def make():
        return make_row_controller("pi", cfg, model)

    cells = oracle_cells(plant, make, plan, optimise=args.optimise, optimise_evals=args.evals,
                         progress=log, wide=args.scan)
    out["cells"] = [{k: (_clean(v) if isinstance(v, dict) else v) for k, v in c.items()}
                    for c in cells]
    out["eq22"] = summary(cells)
    log(f"eq. 22 M with the pi loop: {out['eq22']}")
    factors = [float(v) for v in args.gain_factors.split(",") if v.strip()]
    out["stronger"] = []
    for fac in factors:
        scaled = pi_cfg.replace(loop_gain=pi_cfg.loop_gain * fac)

        def make_s(scaled=scaled):
            from phaser_ros.core.design import make_controller

            return make_controller(scaled, mode="gain_only")

        cs = oracle_cells(plant, make_s, plan, progress=log)
        entry = dict(factor=fac, loop_gain=scaled.loop_gain, eq22=summary(cs),
                     cells=[{k: c[k]["M"] for k in ("own_feedforward", "oracle_linear")}
                            for c in cs],
                     share_after_reversals=[c["oracle_linear"].get("share_after_reversals")
                                            for c in cs])
        if ident is not None:
            entry["margins"] = loop_margins(scaled, ident)
        log(f"K x{fac:g}: {entry['eq22']} margins {entry.get('margins')}")
        out["stronger"].append(entry)
    out["rows"] = []
    for name in [v.strip() for v in args.rows.split(",") if v.strip()]:
        cs = oracle_cells(plant, lambda name=name: make_row_controller(name, cfg, model), plan,
                          progress=log)
        c_row = cfg[name] if isinstance(cfg, dict) else cfg
        entry = dict(row=name, structure=c_row.notes.get("structure"), loop_gain=c_row.loop_gain,
                     eq22=summary(cs),
                     cells=[{n: c[n]["M"] for n in ("own_feedforward", "oracle_linear")}
                            for c in cs])
        log(f"row {name}: {entry['eq22']}")
        out["rows"].append(entry)
    out["shapes"] = []
    if args.shapes and ident is not None:
        from phaser_ros.core.design import make_controller

        f_hi = max(c["frequency_hz"] for c in plan.cells)
        for sh, k in margin_limited_shapes(pi_cfg, ident, f_hi, args.shapes):
            c_sh = pi_cfg.replace(loop_gain=k, integral_hz=sh.integral_hz,
                                  rolloff_hz=sh.rolloff_hz,
                                  lag_hz=sh.lag[0] if sh.lag else 0.0,
                                  lag_ratio=sh.lag[1] if sh.lag else 10.0)
            cs = oracle_cells(plant, lambda c_sh=c_sh: make_controller(c_sh, mode="gain_only"),
                              plan, progress=log)
            entry = dict(structure=sh.label(), loop_gain=k, margins=loop_margins(c_sh, ident),
                         eq22=summary(cs),
                         cells=[{n: c[n]["M"] for n in ("own_feedforward", "oracle_linear")}
                                for c in cs],
                         share_after_reversals=[c["oracle_linear"].get("share_after_reversals")
                                                for c in cs])
            log(f"{entry['structure']} K {k:.4g}: {entry['eq22']} margins {entry['margins']}")
            out["shapes"].append(entry)
    out["runtime_s"] = time.perf_counter() - t0
    text = json.dumps(out, indent=1, default=float)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            fh.write(text)
    print(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
