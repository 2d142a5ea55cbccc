"""Margin windows estimated through departures of the applied input from the plan.

Over ROS a command can reach the actuator after its tick.  identify sends
each command in reply to the displacement before it, so the actuator holds
the previous command and the excitation pauses a tick; commands on their
own clock are instead estimated by the actuator and the late one is
superseded.  Near the resonance the departure's ring-down moves a 4-period
window's first harmonic by tens of percent (offline on the simulated piezo
at 1 kHz with 0.3 % of the commands late, margin cells up to 43 % off in
gain and 17 deg in phase).  The departure is part of the input, and the
actuator echoed it (``command_applied``), so its effect can be taken out:

* :func:`plant_grid` -- the applied input and the displacement on the
  actuator's own ticks (``Record.plant_cycle``);
* :func:`run_models` -- per margin amplitude an ARX model ``A(q) y = B(q) u
  + d`` fitted by least squares to the run's applied input and displacement
  (several frequencies, its own departures included: well posed);
* :func:`window_estimate` -- the plan continued on the window's own
  alignment over the model's ring-down before it, the applied input's
  departure from it filtered through the model and taken out of the output;
  the lock-in then estimates the response to the plan's input
  (:func:`phaser_ros.core.actuator_id.analyse`).

A window that cannot be so estimated is played again
(:func:`phaser_ros.core.actuator_id.margin_runs_to_remeasure`): its run has
no model (unstable, or a residual above :data:`MAX_MODEL_RESIDUAL`), the
command at the span's start is unknown, a lost echo leaves the correction
ambiguous (:data:`MAX_AMBIGUITY`), or the correction is too large for the
model's accuracy (:func:`max_correction`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from .actuator_id import lockin

__all__ = ["ARX_ORDER", "MAX_CORRECTION", "MAX_CORRECTION_NEAR_NYQUIST",
           "NEAR_NYQUIST_SAMPLES_PER_PERIOD", "max_correction", "MAX_AMBIGUITY",
           "MAX_MODEL_RESIDUAL", "RING_DECAY", "FIT_RING_TOL", "ring_envelope",
           "RunModel", "PlantGrid", "WindowEstimate", "plant_grid", "run_models",
           "window_estimate", "simulate_late_commands"]

#: ARX orders ``(na, nb)``: ``na`` poles, ``nb + 1`` input taps (u[c] .. u[c - nb])
ARX_ORDER = (3, 3)
#: a window whose correction's first harmonic exceeds this fraction of the
#: measured one is not estimated (the model's error would dominate).  Offline
#: on the piezo, one paused tick in a window: at 250 Hz the 60 Hz cell (4.2
#: samples per period) with a correction of 0.62 came 0.8 % and 1.7 deg off;
#: over ROS at 250 Hz a limit of 0.5 let through cells that moved the design's
#: M 33 % above the offline one (tests/test_identify.py's piezo test), 0.1 not
MAX_CORRECTION = 0.1
#: below this many samples per period the limit is :data:`MAX_CORRECTION_NEAR_NYQUIST`:
#: there the linear model of the departure's response is not enough (the same
#: run: 395.9 Hz, 2.5 samples per period, correction 0.48, gain 7 % off; 490 Hz,
#: 0.35, 3.7 %; 319.9 Hz, 3.1, 0.004, 0.03 %)
NEAR_NYQUIST_SAMPLES_PER_PERIOD = 3.5
MAX_CORRECTION_NEAR_NYQUIST = 0.05
#: a window whose lost echoes leave its correction this uncertain (first harmonic over the
#: measured one, :attr:`WindowEstimate.ambiguity`) is not estimated
MAX_AMBIGUITY = 0.005
#: a run whose ARX one-step residual exceeds this fraction of the output's rms has no model
MAX_MODEL_RESIDUAL = 0.05
#: a departure acts on the ticks until its ring-down has decayed to this fraction
RING_DECAY = 1e-4
#: the Preisach fit leaves out the rows after a departure while its modelled ring exceeds this
#: fraction of the rows' largest |command| (:func:`ring_envelope`); measured in the offline
#: twin (tools/identify_departures.py) against the clean fit's closed-loop M
FIT_RING_TOL = 1e-3


@dataclass
class RunModel:
    """ARX model of one margin amplitude's run: ``b``, ``a`` (``lfilter`` form), its fit."""

    amplitude: float
    b: np.ndarray | None
    a: np.ndarray | None
    residual: float  # one-step residual rms over the output rms
    ring_ticks: int  # ticks a departure's response lasts (to RING_DECAY)
    reason: str = ""  # why there is no model (b is None)


def max_correction(frequency_hz: float, fs_hz: float) -> float:
    """The largest correction (of the first harmonic) a window at ``frequency_hz`` takes."""
    if frequency_hz * NEAR_NYQUIST_SAMPLES_PER_PERIOD > fs_hz:
        return MAX_CORRECTION_NEAR_NYQUIST
    return MAX_CORRECTION


def _fit_arx(u: np.ndarray, y: np.ndarray, stretches: list[tuple[int, int]],
             order: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Least-squares ARX ``y[c] = sum a_k y[c-k] + sum b_k u[c-k] + d`` over contiguous stretches.

    Returns ``(b, a, residual)`` in :func:`scipy.signal.lfilter` form
    (``a[0] = 1``), residual = one-step residual rms / output rms; None if
    there are too few rows or a lag is missing everywhere.
    """
    na, nb = order
    lag = max(na, nb)
    rows_x, rows_y = [], []
    for s, e in stretches:
        if e - s <= lag + 1:
            continue
        idx = np.arange(s + lag, e)
        cols = [y[idx - k] for k in range(1, na + 1)] + [u[idx - k] for k in range(nb + 1)]
        x = np.column_stack(cols + [np.ones(idx.size)])
        ok = np.all(np.isfinite(x), axis=1) & np.isfinite(y[idx])
        rows_x.append(x[ok])
        rows_y.append(y[idx][ok])
    if not rows_x:
        return None
    x, t = np.concatenate(rows_x), np.concatenate(rows_y)
    if t.size < 20 * x.shape[1]:
        return None
    coef, *_ = np.linalg.lstsq(x, t, rcond=None)
    resid = t - x @ coef
    spread = float(np.std(t))
    rel = float(np.sqrt(np.mean(resid ** 2)) / spread) if spread > 0 else math.inf
    a = np.r_[1.0, -coef[:na]]
    b = coef[na:na + nb + 1]
    return b, a, rel


def _ring_ticks(a: np.ndarray) -> int:
    r = float(np.max(np.abs(np.roots(a)))) if a.size > 1 else 0.0
    if r <= 0.0:
        return 1
    return int(math.ceil(math.log(RING_DECAY) / math.log(r)))


@dataclass
class PlantGrid:
    """The actuator's ticks, contiguous from its first echoed one.

    ``u``: the command applied at each tick (NaN: unknown -- its echo lost
    where the excitation did not advance in step around it); ``y``: the
    displacement (NaN: lost); ``tau``: the excitation time of the record row
    the tick is (NaN: none); ``c0``: the first tick's cycle number;
    ``memory_t``: sorted excitation times (s) of the departures that can
    change a hysteretic plant's memory: a skipped plan sample that was a
    turning point of the plan, an estimated value outside the applied
    values around it (a new extremum).  A hold applies no new value, and a
    value between its neighbours or a skipped sample on a monotonic stretch
    leaves the sequence of dominant extrema as it was.
    """

    c0: int
    u: np.ndarray
    y: np.ndarray
    tau: np.ndarray
    memory_t: np.ndarray


def plant_grid(record, plan) -> PlantGrid | None:
    """The :class:`PlantGrid` of a record with the actuator's echo, None without one."""
    if record.plant_u.size < 3 or record.plant_cycle.size != record.plant_u.size:
        return None
    fs = record.fs_hz
    cyc = np.asarray(record.plant_cycle, dtype=np.int64)
    c0 = int(cyc[0])
    n = int(cyc[-1]) - c0 + 1
    pos = cyc - c0
    u = np.full(n, math.nan)
    y = np.full(n, math.nan)
    tau = np.full(n, math.nan)
    u[pos], y[pos], tau[pos] = record.plant_u, record.plant_y, record.plant_tau
    # a tick whose echo was lost, between two rows the excitation advanced in step over:
    # the plan's command at it (a lost message is no departure)
    rows = np.flatnonzero(np.isfinite(tau))
    lost = np.flatnonzero(np.isnan(u))
    if lost.size and rows.size > 1:
        k = np.clip(np.searchsorted(rows, lost), 1, rows.size - 1)
        r0, r1 = rows[k - 1], rows[k]
        step = np.abs((tau[r1] - tau[r0]) * fs - (r1 - r0)) < 0.25
        ok = step & (r0 < lost) & (lost < r1)
        t_due = tau[r0] + (lost - r0) / fs
        due, _ = plan.commands(t_due[ok])
        u[lost[ok]] = due
    memory: list[float] = []
    gaps = np.flatnonzero(np.diff(rows) > 0)
    for g in gaps:
        r0, r1 = int(rows[g]), int(rows[g + 1])
        adv = int(round((tau[r1] - tau[r0]) * fs))
        if adv > r1 - r0 or adv > 1 and r1 - r0 == 1:
            # plan samples skipped: a memory change if one was a turning point of the plan
            t_skip = tau[r0] + np.arange(1, adv) / fs
            around, _ = plan.commands(np.r_[tau[r0], t_skip, tau[r1]])
            turn = (np.diff(np.sign(np.diff(around))) != 0)
            if turn.any():
                memory.append(float(t_skip[0]))
        if r1 - r0 > 1:
            # a value never sent: a memory change if outside its neighbours (a new extremum)
            mid = u[r0 + 1:r1]
            lo_v, hi_v = min(u[r0], u[r1]), max(u[r0], u[r1])
            new_value = np.isfinite(mid) & ((mid < lo_v) | (mid > hi_v))
            memory.extend((tau[r0] + (np.flatnonzero(new_value) + 1) / fs).tolist())
    return PlantGrid(c0, u, y, tau, np.sort(np.asarray(memory, dtype=float)))


def run_models(grid: PlantGrid, plan, fs: float, order: tuple[int, int] = ARX_ORDER
               ) -> dict[float, RunModel]:
    """An ARX :class:`RunModel` per margin amplitude (its segments above the band, copies too)."""
    top = plan.band_hz[1] * (1 + 1e-9)
    by_amp: dict[float, list] = {}
    for seg in plan.segments:
        if seg.kind == "margin" and seg.frequency_hz > top:
            by_amp.setdefault(float(seg.amplitude), []).append(seg)
    rows = np.flatnonzero(np.isfinite(grid.tau))
    out: dict[float, RunModel] = {}
    for amp, segs in by_amp.items():
        stretches = []
        for seg in segs:
            lo, hi = np.searchsorted(grid.tau[rows], [seg.t0_s - 1e-9,
                                                      seg.t0_s + seg.duration_s - 1e-9])
            if hi - lo > 1:
                stretches.append((int(rows[lo]), int(rows[hi - 1]) + 1))
        fit = _fit_arx(grid.u, grid.y, stretches, order)
        if fit is None:
            out[amp] = RunModel(amp, None, None, math.nan, 0, "too few samples for the model")
            continue
        b, a, rel = fit
        if not np.all(np.abs(np.roots(a)) < 1.0):
            out[amp] = RunModel(amp, None, None, rel, 0, "the fitted model is unstable")
        elif rel > MAX_MODEL_RESIDUAL:
            out[amp] = RunModel(amp, None, None, rel, 0,
                                f"the model's residual is {100 * rel:.1f} % of the output "
                                f"(limit {100 * MAX_MODEL_RESIDUAL:g} %)")
        else:
            out[amp] = RunModel(amp, b, a, rel, _ring_ticks(a))
    return out


def ring_envelope(models) -> np.ndarray | None:
    """How long a departure rings: per tick after it, the largest later deviation of the
    models' step response from its final value, over that final value (the longest-ringing
    model's; non-increasing). A departure of ``du`` input units rings by at most
    ``du * env[n]`` (input units, through the static gain) ``n`` ticks after it. None
    without a model."""
    env = None
    for m in models:
        if m.b is None:
            continue
        g0 = float(np.sum(m.b) / np.sum(m.a))
        if not (math.isfinite(g0) and g0 != 0.0):
            continue
        n = max(2, m.ring_ticks + 1)
        step = signal.lfilter(m.b, m.a, np.ones(n))
        dev = np.abs(step / g0 - 1.0)
        e = np.maximum.accumulate(dev[::-1])[::-1]
        if env is None:
            env = e
        else:
            k = max(env.size, e.size)
            env = np.maximum(np.pad(env, (0, k - env.size)), np.pad(e, (0, k - e.size)))
    return env


@dataclass
class WindowEstimate:
    """A margin window on the actuator's ticks, the departures' response taken out.

    ``t``: excitation times of the window's ticks on the window's own
    alignment (s); ``u``: the plan's command at them; ``y``: displacement
    minus ``y_dev``, the modelled response to the departures of the applied
    input from that plan over the ring-down before the window and in it;
    ``departures``: ticks of that span whose applied command was not the
    plan's; ``reason``: why the window cannot be estimated ('' if it can);
    ``ambiguity``: the first harmonic (over the measured one) by which the
    correction differs between the two commands a tick whose echo was lost
    can have applied (:data:`MAX_AMBIGUITY`).
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    y_dev: np.ndarray
    departures: int
    reason: str = ""
    ambiguity: float = 0.0


def window_estimate(seg, grid: PlantGrid, model: RunModel, plan, fs: float) -> WindowEstimate:
    """Estimate of one margin window through the departures before and in it.

    The window's alignment is its rows' (the most common ``cycle - tau *
    fs``); the plan's input is continued on that alignment back over the
    model's ring-down (``ring_ticks``), the applied input's departure from
    it filtered through the run's model (zero state at the span's start:
    earlier departures have decayed to ``RING_DECAY``) and taken out of the
    output.  A hold that paused the excitation, a skipped command and the
    actuator's own estimate are all such departures.
    """
    empty = np.zeros(0)
    a, b = seg.window_s
    rows = np.flatnonzero(np.isfinite(grid.tau))
    lo, hi = np.searchsorted(grid.tau[rows], [a - 1e-9, b - 1e-9])
    if hi - lo < 8:
        return WindowEstimate(empty, empty, empty, empty, 0, "too few samples in the window")
    wr = rows[lo:hi]
    offsets = np.round(wr - grid.tau[wr] * fs).astype(np.int64)
    vals, counts = np.unique(offsets, return_counts=True)
    off = int(vals[np.argmax(counts)])
    c_a = int(math.ceil(a * fs - 1e-6)) + off  # the window's first and last tick on it
    c_b = int(math.ceil(b * fs - 1e-6)) + off
    c_s = c_a - model.ring_ticks
    if c_s < 0 or c_b > grid.u.size:
        return WindowEstimate(empty, empty, empty, empty, 0, "the ring-down span is not recorded")
    span = np.arange(c_s, c_b)
    t_span = (span - off) / fs
    u_ref, _ = plan.commands(t_span)
    w = slice(c_a - c_s, c_b - c_s)
    y = grid.y[c_a:c_b]
    ok = np.isfinite(y)
    u_a = grid.u[c_s:c_b]
    unknown = np.isnan(u_a)
    if unknown[0]:
        return WindowEstimate(empty, empty, empty, empty, 0,
                              "a command applied in the span is unknown (its echo lost)")
    # a tick whose echo was lost applied the command before it or the one after it
    # (the actuator applies the newest): both are filtered, the mean taken out of
    # the output, and the window refused if the two differ (ambiguity)
    # a row on the window's alignment applied the plan's command (as sent: its stamp is the
    # excitation time to the nanosecond, which moves a 255 Hz command by ~5e-6)
    tau_s = grid.tau[c_s:c_b]
    in_step = np.isfinite(tau_s) & (np.abs(span - tau_s * fs - off) < 0.25)
    devs = []
    for fill in ("before", "after"):
        u_f = _filled(u_a, fill)
        dev = np.where(in_step, 0.0, u_f - u_ref)
        moved = np.abs(dev) > 1e-9 * np.maximum(1.0, np.abs(u_ref))
        devs.append((signal.lfilter(model.b, model.a, np.where(moved, dev, 0.0)), moved))
    y_dev = 0.5 * (devs[0][0] + devs[1][0])
    ambiguity = 0.0
    if unknown.any():
        f = seg.frequency_hz
        t_w = t_span[w][ok]
        if t_w.size < 8:
            return WindowEstimate(empty, empty, empty, empty, 0, "too few samples in the window")
        d_ab, _ = lockin(t_w, (devs[0][0] - devs[1][0])[w][ok], f)
        y1, _ = lockin(t_w, y[ok], f)
        ambiguity = abs(d_ab) / abs(y1) if abs(y1) > 0 else math.inf
    moved = devs[0][1] | devs[1][1]
    return WindowEstimate(t_span[w][ok], u_ref[w][ok], (y - y_dev[w])[ok], y_dev[w][ok],
                          int(moved.sum()), ambiguity=ambiguity)


def _filled(u: np.ndarray, fill: str) -> np.ndarray:
    """``u`` with its NaN entries filled from the entry before (``'before'``) or after."""
    x = u if fill == "before" else u[::-1]
    idx = np.where(np.isnan(x), 0, np.arange(x.size))
    np.maximum.accumulate(idx, out=idx)
    out = x[idx]
    if fill != "before":
        out = out[::-1]
    # an unknown last entry (after) has nothing after it: the one before
    return np.where(np.isnan(out), _filled(u, "before") if fill != "before" else out, out)


def simulate_late_commands(plan, late: set[int], plant, protocol: str = "reply",
                           lead: int = 10):
    """The offline twin of a ROS identify run whose commands at the ticks ``late`` came late.

    Runs ``plan`` on ``plant`` (``reset``/``simulate``) one actuator tick at a
    time and pairs what a ROS run would receive (displacement,
    ``command_applied`` echo, the commands sent) with
    :func:`~phaser_ros.core.actuator_id.pair_samples`: a
    :class:`~phaser_ros.core.actuator_id.Record` with the echo.

    ``protocol`` 'reply' (identify's: each command is sent in reply to the
    displacement before it): the actuator holds the previous command at a
    late tick and the excitation pauses a tick.  'trend': the commands keep
    their own clock; at a late tick the actuator applies its missing-command
    estimate and the late command is superseded (never applied).  'ahead'
    (``identify --lead-ms``): as 'trend', each command published ``lead``
    ticks before its tick and stamped for it; a late one came after its tick.
    """
    if protocol not in ("reply", "trend", "ahead"):
        raise ValueError(f"protocol must be 'reply', 'trend' or 'ahead', got {protocol!r}")
    from .actuator_id import pair_samples
    from .supervisor import MissingCommandEstimator

    tau = plan.samples()
    u_plan, seg = plan.commands(tau)
    period, start = int(round(1e9 / plan.fs_hz)), 10**12
    est = MissingCommandEstimator(period)
    applied, which = [], []  # per tick: value, plan sample applied (-1: none of the plan's)
    c, k, newest = 0, 0, -1
    while k < tau.size:
        if c in late:
            if protocol == "reply":
                applied.append(applied[-1] if applied else 0.0)
                which.append(which[-1] if which else -1)
            else:
                boundary = start + (c - 1) * period
                stamp = start + newest * period - period // 2
                applied.append(est.command(float(u_plan[newest]), stamp, boundary)
                               if newest >= 0 else 0.0)
                which.append(-1)
                k += 1  # this tick's command is superseded
        else:
            if protocol != "reply":
                est.command(float(u_plan[k]), start + k * period - period // 2,
                            start + (c - 1) * period)
            applied.append(float(u_plan[k]))
            which.append(k)
            newest = k
            k += 1
        c += 1
    applied = np.asarray(applied)
    plant.reset()
    y = np.asarray(plant.simulate(applied), dtype=float)
    stamps = start + np.arange(applied.size, dtype=np.int64) * period
    disp = list(zip(stamps.tolist(), (stamps + period // 10).tolist(), y.tolist()))
    echo = list(zip(stamps.tolist(), applied.tolist()))
    first: dict[int, int] = {}
    for cc, kk in enumerate(which):
        if kk >= 0:
            first.setdefault(kk, cc)
    sent, last = [], 0
    for kk in range(tau.size):  # before the tick that applied it; a superseded one after its tick
        cc = first.get(kk)
        if cc is None:
            pub = start + first.get(kk + 1, last) * period - period // 2
        elif protocol == "ahead":  # sent lead ticks before its tick
            pub, last = start + (cc - lead) * period - period // 2, cc
        else:
            pub, last = start + cc * period - period // 4, cc
        sent.append((pub, start + int(round(tau[kk] * 1e9)), float(u_plan[kk]), int(seg[kk])))
    return pair_samples(disp, echo, sent, start, plan.fs_hz, "ros")
