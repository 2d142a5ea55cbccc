"""Identification of an actuator from an excitation record (no ROS).

* :class:`Record` -- paired (excitation time, command applied, displacement)
  samples of one run, from any source; :func:`pair_samples` builds one from
  what a ROS run or a bag received (exact with the actuator's applied-command
  echo, by transport latency otherwise); :func:`simulate_plan` from an
  in-process plant;
* :func:`lockin` -- least-squares harmonics of irregularly sampled data, and
  :func:`analyse` -- gain and phase per segment of an
  :class:`~phaser_ros.core.excitation.ExcitationPlan`;
* :func:`check` -- the consistency checks a design needs (flat quasistatic
  band, monotonic ``phi(A)``, noise, lost samples, every margin cell
  estimable: holds and skipped commands are part of the input, see
  :func:`_segment_result`, :func:`margin_problem`);
* :func:`fit_model` (the inverse compensator's Preisach model) and
  :func:`design` -- the one design procedure
  (:func:`~phaser_ros.core.design.design_controller`) on an identification;
* :func:`offline_identification` -- a preset's plan run on the simulated
  transducer (the ROS run's reference);
* :func:`response_to_dict` / :func:`response_from_dict` -- a
  :class:`~phaser_ros.core.identification.FrequencyResponse` as JSON data.

How the ROS run excites, times and pairs is told in :mod:`phaser_ros.apps.identify`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from .excitation import ExcitationPlan, ExcitationSegment, default_plan

__all__ = [
    "IdentificationError",
    "Record",
    "AppliedInput",
    "SegmentResult",
    "Identification",
    "lockin",
    "analyse",
    "simulate_plan",
    "check",
    "fit_model",
    "design",
    "ROS_EXTRA_DELAY_S",
    "offline_identification",
    "pair_samples",
    "cycle_indices",
    "stamp_rate",
    "command_departures",
    "margin_runs_to_remeasure",
    "response_to_dict",
    "response_from_dict",
]


class IdentificationError(RuntimeError):
    """The data do not support a design (the message says why)."""



# ---------------------------------------------------------------------------
# records and analysis
# ---------------------------------------------------------------------------
@dataclass
class Record:
    """Paired samples of one run.

    Attributes
    ----------
    t : ndarray
        Excitation time of the command applied at each sample, from the plan
        start (s): the stamp the identify node put on that command
        (``k / rate`` offline).  Strictly increasing (held samples dropped).
    u : ndarray
        Command applied at each sample (input units).
    y : ndarray
        Displacement at each sample (output units).
    fs_hz : float
        Nominal sample rate (Hz).
    source : str
        'offline', 'ros' or 'bag'.
    stats : dict
        Transport statistics (received, paired, uncertain, latency ...).
    held_t : ndarray
        Excitation times of the samples dropped as holds (the actuator
        applied the previous command again), counted against each window.
    disturbed_t : ndarray
        Excitation times (s) at which the command sequence the plant saw
        departed from the plan (see :func:`command_departures`): a hold, a
        skipped command, or a command the identify node never sent (the
        actuator's own estimate of a missing one).  Judged per margin run.
    applied : AppliedInput or None
        The actuator's input cycle by cycle (from its echo), None offline.
    memory_t, memory_u : ndarray
        The departures that can change the hysteresis memory: each skipped
        plan command (its excitation time and value) and each command the
        actuator estimated (the
        excitation time due and the value applied).  A hold repeats a value
        the plant already had and changes no memory (see :func:`_judge_margins`).
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    fs_hz: float
    source: str = "offline"
    stats: dict = field(default_factory=dict)
    held_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    disturbed_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    applied: "AppliedInput | None" = None
    memory_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    memory_u: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class AppliedInput:
    """What the actuator applied at each of its cycles (holds and departures included).

    The lock-in of a record with one estimates ``Y1 / U1`` on the actuator's
    own time grid, with ``U1`` the first harmonic of the input the plant saw:
    a held, skipped or estimated command is part of the input, not an error
    in it (:func:`_segment_result`).

    Attributes
    ----------
    t : ndarray
        Actuator time of each sample (s, its cycle number over the nominal
        rate, any origin), increasing.
    u : ndarray
        Command the actuator applied at that sample (input units): the echo.
    y : ndarray
        Displacement at that sample (output units).
    tau : ndarray
        Excitation time (s from the plan start) of the plan command the
        sample counts to: the applied one (a held one again at a hold), or
        for a command the actuator estimated, the last plan command before
        it.  Windows select their samples by it.
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    tau: np.ndarray


@dataclass
class SegmentResult:
    """Lock-in of one measurement window.

    ``gain`` and ``phase_deg`` of ``Y1/U1`` (negative = lag); ``phase_std_deg``
    the standard deviation of the phase from the fit residual (noise beyond
    the first 10 harmonics); ``expected``/``received`` samples in the window
    (``expected``: the plan's sample instants inside it) and ``drop_fraction``;
    ``disturbed``: departures of the applied command sequence from the plan
    over the whole segment, settling included (``Record.disturbed_t``), and
    for a margin run over its run's segments before it (:func:`analyse`);
    ``used``: False for a margin run superseded by a cleaner measurement of
    the same amplitude and frequency (a re-measurement, see :func:`analyse`);
    ``memory``: departures before the segment whose change of the
    hysteresis memory was not yet wiped out at its window (:func:`_judge_margins`);
    ``fitted``: departures whose ring-down was fitted with the first
    harmonic (:func:`_ring_fit`), ``inflation`` the factor by which that fit
    widens the first harmonic's standard error (1 without).
    """

    segment: ExcitationSegment
    gain: float
    phase_deg: float
    phase_std_deg: float
    expected: int
    received: int
    y_min: float
    y_max: float
    held: int = 0
    disturbed: int = 0
    used: bool = True
    memory: int = 0
    fitted: int = 0
    inflation: float = 1.0

    @property
    def drop_fraction(self) -> float:
        """Missing or held samples over the expected ones (may exceed 1: a window held long).

        A hold (the actuator applying the previous command again because the
        next one came late) is counted with the losses: it is harmless for a
        rate-independent hysteresis but distorts what the plant's own dynamics
        see (a resonance rings, the phase shifts by tenths of a degree at 10 %
        holds on the piezo at 10 Hz).
        """
        if not self.expected:
            return 1.0
        return (max(0, self.expected - self.received) + self.held) / self.expected


def lockin(t: np.ndarray, x: np.ndarray, f_hz: float, harmonics: int = 1
           ) -> tuple[complex, float]:
    """Least-squares first harmonic of samples ``x`` at times ``t`` (any spacing).

    Fits ``c + sum_h Re(X_h exp(j 2 pi h f t))`` for ``h = 1..harmonics``.

    Returns
    -------
    X1 : complex
        First-harmonic phasor: ``|X1|`` peak amplitude, ``angle(X1)`` phase (rad)
        of ``|X1| cos(2 pi f t + angle)``.
    rms_residual : float
        RMS of what the fit leaves (units of ``x``).
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    if t.size != x.size or t.size < 2 * harmonics + 2:
        raise ValueError(f"lockin needs >= {2 * harmonics + 2} samples, got {t.size}")
    w = 2.0 * math.pi * f_hz * (t - t[0])
    cols = [np.ones_like(t)]
    for h in range(1, harmonics + 1):
        cols += [np.cos(h * w), np.sin(h * w)]
    a = np.column_stack(cols)
    coef, *_ = np.linalg.lstsq(a, x, rcond=None)
    resid = x - a @ coef
    dof = max(1, t.size - a.shape[1])
    rms = float(math.sqrt(float(resid @ resid) / dof))
    # referred to t = 0 of the window's first sample; the common phase cancels in Y/U
    return complex(coef[1], -coef[2]), rms


def _count_in(times: np.ndarray | None, a: float, b: float) -> int:
    """Number of sorted ``times`` in ``[a, b)`` (s, with the plan's 1 ns tolerance)."""
    if times is None or not times.size:
        return 0
    h0, h1 = np.searchsorted(times, [a - 1e-9, b - 1e-9])
    return int(h1 - h0)


#: a departure's ring-down is fitted while the slowest fitted pole keeps this fraction of it
RING_DECAY = 1e-4
#: samples right after a departure fitted freely (the plant's feed-through of it)
RING_TAPS = 1
#: windows with fewer samples per period are not estimated through a departure: offline on the
#: piezo at 1 kHz one skipped command before the 396 Hz or 490 Hz window (2-2.5 samples per
#: period) left the fitted cell 13-130 % off, at 260 Hz (3.8) within 1.6 %; at 250 Hz a hold in
#: the 80 Hz window (3.1) 8 %, in the 60 Hz window (4.2) 0.5 %
FIT_MIN_SAMPLES_PER_PERIOD = 3.5
#: a window whose fitted ring-downs widen the first harmonic's standard error by more than
#: this factor cannot be estimated (too few samples left for the sine: near Nyquist)
MAX_INFLATION = 3.0


@dataclass
class _Ring:
    """The plant's ring-down (z-plane ``poles``) and the departures of one margin run."""

    poles: np.ndarray
    cycles: np.ndarray  # the actuator cycle of each AppliedInput sample
    onsets: np.ndarray  # cycles at which the applied sequence left the plan, sorted
    n_ring: int  # cycles after which a ring-down has decayed to RING_DECAY
    segments: list  # the run's margin segments above the band, in plan order (copies too)
    plan: ExcitationPlan


def _departure_onsets(applied: AppliedInput, plan: ExcitationPlan, fs: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``(cycles, onsets)``: each applied sample's cycle, and where the sequence left the plan.

    An onset is a sample whose excitation time did not advance by as many
    samples as the actuator's cycles since the previous one (a hold, a
    skipped command; a lost message advances both alike), or whose value is
    not the plan's command at its excitation time (an estimated command).
    """
    cyc = np.round(applied.t * fs).astype(np.int64)
    if cyc.size < 2:
        return cyc, np.zeros(0, dtype=np.int64)
    step = np.round(np.diff(applied.tau) * fs).astype(np.int64) != np.diff(cyc)
    u_plan, _ = plan.commands(applied.tau)
    off = np.abs(applied.u - u_plan) > 1e-9 * np.maximum(1.0, np.abs(u_plan))
    mark = np.concatenate([[off[0]], step | off[1:]])
    return cyc, np.unique(cyc[mark])


def _ring_poles(applied: AppliedInput, cycles: np.ndarray, segments: Sequence[ExcitationSegment],
                order: int = 2) -> np.ndarray | None:
    """Poles of the plant's ring-down from an ARX fit of the run's applied input and output.

    ``y[c] = sum_k a_k y[c-k] + sum_k b_k u[c-k] + d`` over the samples of
    ``segments`` with ``order`` consecutive cycles before them (several
    frequencies: the fit is well posed); the roots of ``1 - sum a_k z^-k``.
    Offline on the piezo at 1 kHz: 0.29487 +- 0.90612j against the
    discretised resonance's 0.29499 +- 0.90675j.  None if the fit fails or a
    pole is not inside the unit circle.
    """
    mask = np.zeros(applied.tau.size, dtype=bool)
    for seg in segments:
        j0, j1 = np.searchsorted(applied.tau, [seg.t0_s - 1e-9, seg.t0_s + seg.duration_s - 1e-9])
        mask[j0:j1] = True
    idx = np.nonzero(mask)[0]
    idx = idx[idx >= order]
    ok = cycles[idx] - cycles[idx - order] == order
    idx = idx[ok]
    if idx.size < 10 * (2 * order + 2):
        return None
    cols = [applied.y[idx - k] for k in range(1, order + 1)]
    cols += [applied.u[idx - k] for k in range(order + 1)]
    cols.append(np.ones(idx.size))
    try:
        coef, *_ = np.linalg.lstsq(np.column_stack(cols), applied.y[idx], rcond=None)
        poles = np.roots(np.r_[1.0, -coef[:order]])
    except (np.linalg.LinAlgError, ValueError):
        return None
    if not np.all(np.isfinite(poles)) or np.any(np.abs(poles) >= 1.0):
        return None
    return poles


def _ring_fit(seg: ExcitationSegment, applied: AppliedInput, j0: int, j1: int, ring: _Ring,
              onsets: np.ndarray, fs: float):
    """The window's in-step samples with the departures' ring-downs taken out of the output.

    Fitted over a span from the start of the segment the earliest departure
    falls in (at most three segments of the run back) to the window's end,
    on the actuator's grid: per segment its sine and harmonics against the
    excitation phase (after a hold or a skip the steady response follows the
    applied command), the free response of the plant (``Re, Im p^n``, ``p``
    the ring poles, ``n`` cycles since) from each segment's start -- its own
    transient, which the plan has in every run, is kept -- and from each
    departure, which is subtracted.  Returns ``(tau, u, y, inflation)``:
    excitation times, plan commands and corrected outputs of the window's
    samples at which the plan's command was applied for the first time, and
    the factor by which the departure columns widen the standard error of
    the window's first harmonic.
    """
    segs = ring.segments
    i = next((k for k, x in enumerate(segs) if x is seg), None)
    if i is None:
        return None
    first_tau = applied.tau[np.searchsorted(ring.cycles, onsets[0])] if onsets.size else seg.t0_s
    span = [seg]
    while (len(span) < 4 and first_tau < span[0].t0_s - 1e-9 and i - len(span) >= 0
           and abs(segs[i - len(span)].t0_s + segs[i - len(span)].duration_s - span[0].t0_s)
           < 1e-9):
        span.insert(0, segs[i - len(span)])
    js0 = int(np.searchsorted(applied.tau, span[0].t0_s - 1e-9))
    c = ring.cycles[js0:j1]
    tau = applied.tau[js0:j1]
    n = c.size
    cols: list[np.ndarray] = [np.ones(n)]
    h1 = None
    for x in span:
        inside = ((tau >= x.t0_s - 1e-9) & (tau < x.t0_s + x.duration_s - 1e-9)).astype(float)
        w = 2.0 * math.pi * x.frequency_hz * (tau - x.t0_s)
        n_h = max(1, min(10, int(0.5 * fs / x.frequency_hz) - 1))
        if x is seg:
            h1 = len(cols)
        for h in range(1, n_h + 1):
            cols += [inside * np.cos(h * w), inside * np.sin(h * w)]

    def free(cd: int) -> list[np.ndarray]:
        k = c - cd
        out = []
        for p in ring.poles:
            if p.imag < -1e-12:
                continue
            z = np.where(k >= 0, p ** np.maximum(k, 0), 0.0)
            out.append(z.real)
            if abs(p.imag) > 1e-12:
                out.append(z.imag)
        return out

    for x in span:
        cols += free(int(c[np.searchsorted(tau, x.t0_s - 1e-9)]))
    n_keep = len(cols)
    for cd in onsets[onsets >= c[0]]:
        cols += free(int(cd))
        for tap in range(RING_TAPS):  # the direct feed-through of the departure's samples
            cols.append((c == cd + tap).astype(float))
    m = np.column_stack(cols)
    if m.shape[1] > n - 2 or h1 is None:
        return None
    coef, *_ = np.linalg.lstsq(m, applied.y[js0:j1], rcond=None)
    try:
        v1 = np.diag(np.linalg.pinv(m.T @ m))[h1:h1 + 2]
        v0 = np.diag(np.linalg.pinv(m[:, :n_keep].T @ m[:, :n_keep]))[h1:h1 + 2]
        inflation = float(math.sqrt(max(v1 / v0)))
    except (np.linalg.LinAlgError, ValueError, ZeroDivisionError):
        return None
    y = applied.y[js0:j1] - m[:, n_keep:] @ coef[n_keep:]
    w0 = j0 - js0
    tw, uw, yw = tau[w0:], applied.u[j0:j1], y[w0:]
    u_plan, _ = ring.plan.commands(tw)
    first = np.concatenate([[True], np.diff(tw) > 1e-12])
    keep = first & (np.abs(uw - u_plan) <= 1e-9 * np.maximum(1.0, np.abs(u_plan)))
    return tw[keep], uw[keep], yw[keep], inflation


def _segment_result(seg: ExcitationSegment, t: np.ndarray, u: np.ndarray, y: np.ndarray,
                    fs: float, held_t: np.ndarray | None = None,
                    disturbed_t: np.ndarray | None = None,
                    applied: AppliedInput | None = None,
                    ring: _Ring | None = None) -> SegmentResult:
    """Lock-in of one window (see :class:`SegmentResult`).

    The pairs ``(t, u, y)`` are fitted against the excitation time: for a
    rate-independent plant a hold changes nothing and a skipped command is
    one sample fewer.  Where the plant's dynamics matter (a margin segment
    given a ``ring``) and the applied input left the plan within a ring-down
    of the window, the window is fitted on the actuator's grid with the
    departures' ring-downs (:func:`_ring_fit`): offline one skipped command
    in the piezo's 200 Hz window at 1 kHz moved the plain estimate by 21 %
    and 31 deg, the fitted one by 0.04 % and 0.04 deg.
    """
    a, b = seg.window_s
    i0, i1 = np.searchsorted(t, [a - 1e-9, b - 1e-9])
    # the plan's sample instants k / fs inside the window (same tolerance as above)
    expected = max(0, math.ceil((b - 1e-9) * fs) - math.ceil((a - 1e-9) * fs))
    n = i1 - i0
    held = _count_in(held_t, a, b)
    disturbed = _count_in(disturbed_t, seg.t0_s, seg.t0_s + seg.duration_s)
    nothing = SegmentResult(seg, math.nan, math.nan, math.inf, expected, int(n), math.nan,
                            math.nan, held, disturbed)
    if n < 8:
        return nothing
    f = seg.frequency_hz
    if ring is not None and applied is not None:
        j0, j1 = np.searchsorted(applied.tau, [a - 1e-9, b - 1e-9])
        if j1 - j0 >= 8:
            c0, c1 = ring.cycles[j0], ring.cycles[j1 - 1]
            k0, k1 = np.searchsorted(ring.onsets, [c0 - ring.n_ring, c1 + 1])
            onsets = ring.onsets[k0:k1]
            if onsets.size:
                fit = _ring_fit(seg, applied, j0, j1, ring, onsets, fs)
                if fit is None or fit[0].size < 8:
                    return SegmentResult(seg, math.nan, math.nan, math.inf, expected, int(n),
                                         math.nan, math.nan, held, disturbed,
                                         fitted=int(onsets.size), inflation=math.inf)
                ts, us, ys, inflation = fit
                n = ts.size
                U, _ = lockin(ts, us, f)
                n_h = max(1, min(10, int(0.5 * fs / f) - 1, (n - 2) // 2 - 1))
                Y, ry = lockin(ts, ys, f, harmonics=n_h)
                r = Y / U
                std = (math.degrees(inflation * ry / (abs(Y) * math.sqrt(n / 2.0)))
                       if abs(Y) > 0 else math.inf)
                return SegmentResult(seg, abs(r), math.degrees(math.atan2(r.imag, r.real)), std,
                                     expected, int(i1 - i0), float(ys.min()), float(ys.max()),
                                     held, disturbed, fitted=int(onsets.size),
                                     inflation=inflation)
    ts, us, ys = t[i0:i1], u[i0:i1], y[i0:i1]
    U, _ = lockin(ts, us, f)
    n_h = max(1, min(10, int(0.5 * fs / f) - 1, (n - 2) // 2 - 1))
    Y, ry = lockin(ts, ys, f, harmonics=n_h)
    if abs(U) == 0.0:
        return nothing
    r = Y / U
    phase = math.degrees(math.atan2(r.imag, r.real))
    std = math.degrees(ry / (abs(Y) * math.sqrt(n / 2.0))) if abs(Y) > 0 else math.inf
    return SegmentResult(seg, abs(r), phase, std, expected, int(n), float(ys.min()),
                         float(ys.max()), held, disturbed)


def _rings(record: Record, plan: ExcitationPlan) -> dict[float, _Ring]:
    """The :class:`_Ring` of each margin amplitude (none offline or without an echo).

    The poles come from the run's margin segments above the operational band
    (where the dynamics show), re-measured copies included.
    """
    ap = record.applied
    if ap is None or ap.tau.size < 3:
        return {}
    cycles, onsets = _departure_onsets(ap, plan, record.fs_hz)
    out: dict[float, _Ring] = {}
    top = plan.band_hz[1] * (1 + 1e-9)
    by_amp: dict[float, list[ExcitationSegment]] = {}
    for seg in plan.segments:
        if seg.kind == "margin" and seg.frequency_hz > top:
            by_amp.setdefault(float(seg.amplitude), []).append(seg)
    for amp, segs in by_amp.items():
        poles = _ring_poles(ap, cycles, segs)
        if poles is None:
            continue
        slow = float(np.max(np.abs(poles)))
        n_ring = int(math.ceil(math.log(RING_DECAY) / math.log(slow))) if slow > 0 else 1
        out[amp] = _Ring(poles, cycles, onsets, n_ring, segs, plan)
    return out


def _results(record: Record, plan: ExcitationPlan, kinds: tuple[str, ...] = ("id", "margin")
             ) -> list[SegmentResult]:
    """:func:`_segment_result` of every segment of ``kinds``, margins judged (:func:`_judge_margins`)."""
    t, u, y, fs = record.t, record.u, record.y, record.fs_hz
    order = np.argsort(t, kind="stable")
    t, u, y = t[order], u[order], y[order]
    held_t = np.sort(np.asarray(record.held_t, dtype=float))
    dist_t = np.sort(np.asarray(record.disturbed_t, dtype=float))
    rings = _rings(record, plan)
    top = plan.band_hz[1] * (1 + 1e-9)
    results = []
    for seg in plan.segments:
        if seg.kind not in kinds:
            continue
        ring = rings.get(float(seg.amplitude)) if (
            seg.kind == "margin" and seg.frequency_hz > top) else None
        results.append(_segment_result(seg, t, u, y, fs, held_t, dist_t, record.applied, ring))
    _judge_margins(results, record, plan)
    return results


def _margin_key(seg: ExcitationSegment) -> tuple[float, float]:
    return (float(seg.amplitude), float(seg.frequency_hz))


#: a margin segment with at least this many samples per period reaches its amplitude (within
#: cos(pi / 8)) and wipes the hysteresis memory a departure left before it
WIPE_SAMPLES_PER_PERIOD = 8


def _wipes(seg: ExcitationSegment, fs: float) -> bool:
    return seg.frequency_hz * WIPE_SAMPLES_PER_PERIOD <= fs


def _wipe_times(plan: ExcitationPlan, memory_t: np.ndarray, memory_u: np.ndarray) -> np.ndarray:
    """Excitation time (s) at which each memory departure is wiped out (inf: never).

    A skipped or estimated value ``v`` changes the sequence of input extrema
    the Preisach memory holds only until the input again reaches ``v`` on
    the same side (wiping-out property): from the first later plan sample
    with ``u >= v`` (``v > 0``; ``u <= v`` for ``v < 0``) on, the plant's
    memory equals the plan's.
    """
    out = np.full(np.asarray(memory_t).size, math.inf)
    if not out.size:
        return out
    t = plan.samples()
    u, _ = plan.commands(t)
    for i, (td, v) in enumerate(zip(np.asarray(memory_t, float), np.asarray(memory_u, float))):
        k = int(np.searchsorted(t, td + 1e-9, side="right"))
        step = 4096
        while k < t.size:
            chunk = u[k:k + step]
            hit = np.nonzero(chunk >= v - 1e-12 if v > 0 else chunk <= v + 1e-12)[0]
            if hit.size:
                out[i] = t[k + hit[0]]
                break
            k += step
    return out


def _judge_margins(results: list[SegmentResult], record: Record, plan: ExcitationPlan) -> None:
    """The hysteresis memory departures leave at each margin window (``memory``), in place.

    A margin segment of fewer than :data:`WIPE_SAMPLES_PER_PERIOD` samples
    per period counts the skipped or estimated commands whose change of the
    Preisach memory is still active over one of its window's samples
    (:func:`_wipe_times`; a hold changes no memory): near Nyquist the
    sampled sine may not reach a skipped peak for a long time (offline at
    250 Hz one skipped command at 60 Hz moved the 100 Hz phase by 8 deg).
    A slower segment reaches its amplitude within ``cos(pi / 8)`` every
    period and is judged like the identification grid, by its lost or held
    samples (offline one skipped command in the 20 Hz window at 1 kHz moved
    the cell by 0.02 %).  The departures' ring-down is handled by the
    estimate itself (:func:`_ring_fit`); what remains unusable is
    :func:`margin_problem`'s.
    """
    wipe = _wipe_times(plan, record.memory_t, record.memory_u)
    mem_t = np.asarray(record.memory_t, dtype=float)
    for r in results:
        seg = r.segment
        if seg.kind != "margin":
            continue
        if _wipes(seg, record.fs_hz):
            r.memory = 0
            continue
        a, b = seg.window_s
        # active over an applied sample of the window: [td, wipe) holds more than the sample
        # right after a skip (which follows it at once on a monotonic stretch)
        r.memory = int(np.sum((mem_t < b - 1e-9) & (wipe > a + 1e-9)
                              & (wipe > mem_t + 1.5 / record.fs_hz)))


def margin_problem(r: SegmentResult, fs: float) -> str:
    """Why a margin measurement cannot be used ('' if it can).

    * no data (a window too short for the lock-in, or for the ring-down fit);
    * the hysteresis memory a departure before it left (``memory``);
    * departures in a segment under :data:`WIPE_SAMPLES_PER_PERIOD` samples
      per period whose ring-down was not fitted (no ring poles for the run);
    * a departure within a ring-down of a window under
      :data:`FIT_MIN_SAMPLES_PER_PERIOD` samples per period (near Nyquist the
      fit does not separate the ring-down from the sampled sine);
    * a ring-down fit that widens the first harmonic's error more than
      :data:`MAX_INFLATION` times (too few samples left for the sine).
    """
    if not math.isfinite(r.phase_deg):
        if r.fitted:
            return f"too few samples to fit {r.fitted} departures' ring-down"
        return f"no data ({r.received} of {r.expected} samples)"
    if r.memory:
        return f"hysteresis memory of {r.memory} skipped commands not yet wiped out"
    if r.fitted and r.segment.frequency_hz * FIT_MIN_SAMPLES_PER_PERIOD > fs:
        return (f"{r.fitted} departures within a ring-down of a window under "
                f"{FIT_MIN_SAMPLES_PER_PERIOD:g} samples per period")
    if r.fitted and r.inflation > MAX_INFLATION:
        return (f"ring-down of {r.fitted} departures fitted at {r.inflation:.1f}x the error "
                f"(limit {MAX_INFLATION:g}x)")
    if r.disturbed and not r.fitted and not _wipes(r.segment, fs):
        return f"{r.disturbed} departures and no ring-down model"
    return ""


def _choose_margin_runs(results: list[SegmentResult], fs: float) -> None:
    """Mark one measurement per margin (amplitude, frequency) as used, in place.

    The first usable one (:func:`margin_problem`); failing that, the one with
    data and the least ring-down inflation, memory and departures (the
    earliest of equals).
    """
    groups: dict[tuple[float, float], list[SegmentResult]] = {}
    for r in results:
        if r.segment.kind == "margin":
            groups.setdefault(_margin_key(r.segment), []).append(r)
    for rs in groups.values():
        good = [r for r in rs if not margin_problem(r, fs)]
        with_data = [r for r in rs if math.isfinite(r.phase_deg)]
        best = good[0] if good else min(with_data or rs, key=lambda r: (
            r.memory, r.inflation if r.fitted else 1.0, r.disturbed))
        for r in rs:
            r.used = r is best


def margin_runs_to_remeasure(record: Record, plan: ExcitationPlan) -> list[ExcitationSegment]:
    """The margin segments to play again: none when every margin cell has a usable measurement.

    A margin (amplitude, frequency) is usable when one of its measurements
    has nothing :func:`margin_problem` refuses: the departures in and
    before it are part of the input (their ring-down fitted, :func:`_ring_fit`),
    but a hysteresis memory they left, a departure within a ring-down of a
    window near Nyquist, or a window too short cannot be estimated.

    Returned, in plan order: for each margin run (the plan's consecutive
    margin segments of one amplitude), each unclean segment with its lead-in:
    the segments from the last one at or before it that wipes the memory
    (:data:`WIPE_SAMPLES_PER_PERIOD`; the run's first if none does).  The
    lead-in matters: near Nyquist the sampled sine does not reach its amplitude, so
    what a hysteretic plant is driven to depends on the segments before (a
    copy of the piezo's 120 Hz run played alone after the 5.0 runs read a
    gain 3 % off; after its run's lower frequencies, as in the plan, the
    same as the clean run).
    """
    results = _results(record, plan, ("margin",))
    clean: set[tuple[float, float]] = set()
    originals: list[ExcitationSegment] = []
    seen: set[tuple[float, float]] = set()
    for r in results:
        key = _margin_key(r.segment)
        if key not in seen:
            seen.add(key)
            originals.append(r.segment)
        if not margin_problem(r, record.fs_hz):
            clean.add(key)
    runs: list[list[ExcitationSegment]] = []
    for seg in originals:
        if runs and runs[-1][-1].amplitude == seg.amplitude and runs[-1][-1].index + 1 == seg.index:
            runs[-1].append(seg)
        else:
            runs.append([seg])
    again: list[ExcitationSegment] = []
    for run in runs:
        take = [False] * len(run)
        for i, seg in enumerate(run):
            if _margin_key(seg) in clean:
                continue
            # this one, from the last segment at or before it that wipes the memory
            first = max((j for j in range(i + 1) if _wipes(run[j], record.fs_hz)), default=0)
            for j in range(first, i + 1):
                take[j] = True
        again.extend(seg for seg, t in zip(run, take) if t)
    return again


@dataclass
class Identification:
    """Everything measured: per-segment results and the responses for the design.

    Attributes
    ----------
    plan : ExcitationPlan
    record : Record
    results : list of SegmentResult
        One per analysed segment (identification and margin runs).
    response : FrequencyResponse
        Identification grid (amplitudes x frequencies).
    loop_response : FrequencyResponse or None
        Margin runs (amplitudes x frequencies), None if the plan has none.
    phase_std_deg : ndarray
        Phase standard deviation per identification cell (deg).
    """

    plan: ExcitationPlan
    record: Record
    results: list
    response: Any
    loop_response: Any
    phase_std_deg: np.ndarray

    def lags(self, band_hz: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """``(amplitudes, lag_deg)``: minus the mean phase over the frequencies in ``band_hz``."""
        from .identification import phase_table

        tab = phase_table(self.response, band_hz)
        return np.asarray(tab.amplitudes), np.asarray(tab.lag_deg)


def _grid_response(results: list, fs: float):
    from .identification import FrequencyResponse

    amps = sorted({r.segment.amplitude for r in results})
    freqs = sorted({r.segment.frequency_hz for r in results})
    gain = np.full((len(amps), len(freqs)), np.nan)
    phase = np.full_like(gain, np.nan)
    std = np.full_like(gain, np.nan)
    for r in results:
        i = amps.index(r.segment.amplitude)
        j = freqs.index(r.segment.frequency_hz)
        gain[i, j], phase[i, j], std[i, j] = r.gain, r.phase_deg, r.phase_std_deg
    return FrequencyResponse(np.asarray(amps), np.asarray(freqs), gain, phase, fs), std


def analyse(record: Record, plan: ExcitationPlan) -> Identification:
    """Lock-in of every identification and margin segment of a record.

    A margin run measured more than once (re-measured by the ROS run after a
    departure from the plan, :func:`margin_runs_to_remeasure`) enters the
    loop response once: its first clean measurement (``SegmentResult.used``).

    Raises
    ------
    IdentificationError
        If a segment of the identification grid has no data at all.
    """
    fs = record.fs_hz
    results = _results(record, plan)
    _choose_margin_runs(results, fs)
    ids = [r for r in results if r.segment.kind == "id"]
    if not ids:
        raise IdentificationError("the plan has no identification segment")
    missing = [r for r in ids if not math.isfinite(r.phase_deg)]
    if missing:
        r = missing[0]
        raise IdentificationError(
            f"no usable data in the identification window A={r.segment.amplitude:g}, "
            f"f={r.segment.frequency_hz:g} Hz ({r.received} of {r.expected} samples)")
    resp, std = _grid_response(ids, fs)
    margins = [r for r in results
               if r.segment.kind == "margin" and r.used and math.isfinite(r.phase_deg)]
    loop = None
    if margins:
        loop, _ = _grid_response(margins, fs)
        if np.any(np.isnan(loop.gain)):
            loop = None  # incomplete grid (a run was lost): the design uses the identification only
    return Identification(plan, record, results, resp, loop, std)


def simulate_plan(plant: Any, plan: ExcitationPlan) -> Record:
    """Run a plan on an in-process plant (``reset``/``simulate``): the offline twin.

    The plant is reset once; the whole plan is one continuous run, sampled at
    ``k / fs_hz``, followed by one second at rest.
    """
    t = plan.samples()
    u, _ = plan.commands(t)
    plant.reset()
    y = np.asarray(plant.simulate(u), dtype=float)
    return Record(t, u, y, plan.fs_hz, "offline", {"received": int(t.size), "paired": int(t.size),
                                                   "uncertain": 0, "pairing": "exact (offline)"})


# ---------------------------------------------------------------------------
# consistency checks
# ---------------------------------------------------------------------------
def _quasistatic_run(freqs: np.ndarray, phase: np.ndarray, band: tuple[float, float],
                     tol_deg: float) -> tuple[float, float, int]:
    """Flat run from the lowest in-band frequency (as :func:`design_controller` finds it)."""
    sel = (freqs >= band[0] * (1 - 1e-9)) & (freqs <= band[1] * (1 + 1e-9))
    fq, pq = freqs[sel], phase[sel]
    if fq.size == 0:
        return math.nan, math.nan, 0
    k = 1
    while k < fq.size and abs(pq[k] - pq[0]) <= tol_deg:
        k += 1
    return float(fq[0]), float(fq[k - 1]), k


#: windows with fewer expected samples are judged pooled per run (kind, amplitude)
MIN_DROP_WINDOW = 100


def _worst_drop(results: Sequence[SegmentResult]) -> tuple[float, str]:
    """Largest lost-or-held fraction over the judged units, and where (see the module doc)."""
    units: list[tuple[float, str]] = []
    short: dict[tuple[str, float], list[SegmentResult]] = {}
    for r in results:
        if not r.used:  # a margin run superseded by its re-measurement
            continue
        if r.expected >= MIN_DROP_WINDOW:
            s = r.segment
            units.append((r.drop_fraction, f"the window A={s.amplitude:g}, f={s.frequency_hz:g} "
                                           f"Hz ({r.received} of {r.expected} applied, {r.held} "
                                           "held"))
        else:
            short.setdefault((r.segment.kind, r.segment.amplitude), []).append(r)
    for (kind, amp), rs in short.items():
        expected = sum(r.expected for r in rs)
        lost = sum(r.drop_fraction * r.expected for r in rs)
        held = sum(r.held for r in rs)
        f_lo = min(r.segment.frequency_hz for r in rs)
        f_hi = max(r.segment.frequency_hz for r in rs)
        units.append((lost / expected if expected else 1.0,
                      f"the {len(rs)} windows under {MIN_DROP_WINDOW} samples of the {kind} run "
                      f"A={amp:g} ({f_lo:g}-{f_hi:g} Hz: {expected} samples expected, "
                      f"{round(lost)} missing or held, {held} held"))
    if not units:
        return 0.0, "no window"
    return max(units, key=lambda u: u[0])


def check(ident: Identification, *, flat_tol_deg: float = 1.0, max_drop_percent: float = 5.0,
          max_phase_std_deg: float = 0.25, monotonic_tol_deg: float | None = None,
          nominal_amplitude: float | None = None, max_uncertain_percent: float = 5.0,
          min_margin_fraction: float | None = 0.3, max_margin_departures: int | None = None
          ) -> dict[str, Any]:
    """Consistency checks of an identification; ``{'ok': bool, 'problems': [...], ...}``.

    * **drops**: in every analysed window at most ``max_drop_percent`` of the
      expected samples missing (windows under :data:`MIN_DROP_WINDOW` samples
      pooled per run);
    * **margin cells estimable**: every margin (amplitude, frequency) the
      design uses has a measurement :func:`margin_problem` finds nothing
      wrong with -- held, skipped or estimated commands are part of the input
      (their ring-down is fitted, :func:`_ring_fit`); what is refused is a
      hysteresis memory they left, or a window too short to fit them in
      (``max_margin_departures``: also refuse more than N departures in a
      used margin segment, the strict rule);
    * **pairing**: without the actuator's applied-command echo, at most
      ``max_uncertain_percent`` of the pairs inferred near a cycle boundary;
    * **margin data**: measurements up to at least ``min_margin_fraction``
      of the Nyquist frequency, else the design's stability margins would rest
      on an extrapolated plant (None skips the check);
    * **noise**: the phase standard deviation of every identification cell
      inside the quasistatic band at most ``max_phase_std_deg``;
    * **flat band**: at the nominal amplitude, the phase stays within
      ``flat_tol_deg`` of its lowest-frequency value over at least two
      measured frequencies of the band (the quasistatic range of Sec. VIII-C);
    * **monotonic**: ``phi(A)`` over the quasistatic range is monotonic in
      the amplitude (either way) within ``monotonic_tol_deg`` (default
      three phase standard deviations, at least 0.05 deg).
    """
    problems: list[str] = []
    out: dict[str, Any] = {}
    fraction, where = _worst_drop(ident.results)
    out["max_drop_percent"] = 100.0 * fraction
    if fraction * 100.0 > max_drop_percent:
        problems.append(
            f"too many lost samples: {100 * fraction:.1f} % missing or held in {where}; "
            f"limit {max_drop_percent:g} %) -- commands reached the actuator late or were "
            "lost: rerun with --rt-priority 50")
    used_margins = [r for r in ident.results if r.segment.kind == "margin" and r.used]
    fs = ident.plan.fs_hz
    out["margin_departures"] = int(sum(r.disturbed for r in used_margins))
    out["margin_departures_fitted"] = int(sum(r.fitted for r in used_margins))
    first_of: dict[tuple[float, float], SegmentResult] = {}
    count: dict[tuple[float, float], int] = {}
    for r in ident.results:
        if r.segment.kind == "margin":
            key = _margin_key(r.segment)
            first_of.setdefault(key, r)
            count[key] = count.get(key, 0) + 1
    # the (amplitude, frequency) whose used measurement is a re-measurement
    out["margin_remeasured"] = sorted(_margin_key(r.segment) for r in used_margins
                                      if first_of[_margin_key(r.segment)] is not r)
    bad = []
    for r in used_margins:
        why = margin_problem(r, fs)
        over = max_margin_departures is not None and r.disturbed > max_margin_departures
        if why or over:
            bad.append((r, why or f"{r.disturbed} departures (limit {max_margin_departures})"))
    out["margin_unusable"] = [dict(amplitude=r.segment.amplitude,
                                   frequency_hz=r.segment.frequency_hz,
                                   measurements=count[_margin_key(r.segment)], reason=why)
                              for r, why in bad]
    if bad:
        worst = sorted(bad, key=lambda b: (-b[0].memory, -(b[0].inflation if b[0].fitted
                                                           else 0.0), -b[0].disturbed))[:3]
        n_cells = len(used_margins)
        problems.append(
            f"margin cells not estimable: {len(bad)} of {n_cells} after their re-measurements "
            "(worst: " + "; ".join(f"A={r.segment.amplitude:g} f={r.segment.frequency_hz:g} Hz "
                                   f"{why}" for r, why in worst)
            + ") -- allow more --margin-retries (details: checks.margin_unusable in the JSON)")
    st = ident.record.stats
    if st.get("paired"):
        unc = 100.0 * st.get("uncertain", 0) / st["paired"]
        out["uncertain_percent"] = unc
        if unc > max_uncertain_percent:
            problems.append(
                f"pairing uncertain: {unc:.1f} % of the (command, displacement) pairs were "
                "inferred within one latency spread of a cycle boundary (limit "
                f"{max_uncertain_percent:g} %) "
                "-- the actuator publishes no applied-command echo and the transport is too "
                "irregular to pair by time; have the driver publish the command it applied, or "
                "lower the rate")
    f_top = max(float(np.max(ident.response.frequencies_hz)),
                float(np.max(ident.loop_response.frequencies_hz)) if ident.loop_response is not None
                else 0.0)
    out["measured_up_to_hz"] = f_top
    nyq = 0.5 * ident.plan.fs_hz
    if min_margin_fraction is not None and f_top < min_margin_fraction * nyq:
        problems.append(
            f"no data above {f_top:g} Hz ({100 * f_top / nyq:.0f} % of Nyquist): the loop's "
            "stability margins (resonance, delay) cannot be checked and the design would "
            "extrapolate the plant -- add margin runs (--margin-amplitudes, --margin-frequencies) "
            f"up to near {nyq:g} Hz, or pass --allow-extrapolated-margins")
    resp = ident.response
    freqs = np.asarray(resp.frequencies_hz)
    amps = np.asarray(resp.amplitudes)
    a0 = nominal_amplitude if nominal_amplitude is not None else float(amps[len(amps) // 2])
    i0 = int(np.argmin(np.abs(amps - a0)))
    q1, q2, n_flat = _quasistatic_run(freqs, np.asarray(resp.phase_deg)[i0], ident.plan.band_hz,
                                      flat_tol_deg)
    out["quasistatic_hz"] = [q1, q2]
    out["flat_points"] = n_flat
    if n_flat < 2:
        problems.append(
            f"no flat band: at A={amps[i0]:g} the phase changes by more than {flat_tol_deg:g} deg "
            f"between the two lowest frequencies of the band {ident.plan.band_hz} "
            f"({np.asarray(resp.phase_deg)[i0].round(2).tolist()} deg at {freqs.tolist()} Hz) -- "
            "no quasistatic range: measure lower frequencies")
        return {"ok": False, "problems": problems, **out}
    sel = (freqs >= q1 * (1 - 1e-9)) & (freqs <= q2 * (1 + 1e-9))
    std = np.asarray(ident.phase_std_deg)[:, sel]
    out["max_phase_std_deg"] = float(np.max(std))
    if not np.all(np.isfinite(std)) or float(np.max(std)) > max_phase_std_deg:
        worst_ij = int(np.nanargmax(np.where(np.isfinite(std), std, np.inf)))
        i, j = np.unravel_index(worst_ij, std.shape)
        problems.append(
            f"too noisy: phase standard deviation {std[i, j]:.3g} deg at A={amps[i]:g}, "
            f"f={freqs[sel][j]:g} Hz exceeds {max_phase_std_deg:g} deg -- raise the amplitude or "
            "measure more periods")
    lags = -np.asarray(resp.phase_deg)[:, sel].mean(axis=1)
    lag_std = std.mean(axis=1) / math.sqrt(max(1, std.shape[1]))
    out["lag_deg"] = lags.tolist()
    out["amplitudes"] = amps.tolist()
    if lags.size > 1:
        tol = monotonic_tol_deg if monotonic_tol_deg is not None else max(0.05, 3.0 * float(
            np.max(lag_std)))
        d = np.diff(lags)
        up = bool(np.all(d >= -tol))
        down = bool(np.all(d <= tol))
        out["monotonic"] = "increasing" if up and not down else (
            "decreasing" if down and not up else ("flat" if up and down else "no"))
        if not (up or down):
            problems.append(
                f"phase not monotonic in the amplitude: phi(A) = "
                f"{', '.join(f'{a:g}: {v:.2f}' for a, v in zip(amps, lags))} deg (tolerance "
                f"{tol:.2g} deg) -- the quasistatic lag must follow the amplitude one way; check "
                "the amplitudes, the offset and the sensor")
    out["ok"] = not problems
    out["problems"] = problems
    return out


# ---------------------------------------------------------------------------
# model (for the inverse compensator) and design
# ---------------------------------------------------------------------------
def fit_model(ident: Identification, quasistatic_hz: tuple[float, float] | None = None,
              n: int = 24, max_rows: int = 6000):
    """Fit the inverse compensator's Preisach model to the identification record.

    Uses the samples of the identification segments whose frequency lies in
    the quasistatic range (rate-independent behaviour), after the
    conditioning cycle; see :func:`phaser_ros.core.inverse.fit_preisach`.
    """
    from .inverse import fit_preisach

    rec = ident.record
    t = rec.t
    q = quasistatic_hz
    if q is None:
        c = check(ident)
        q = tuple(c["quasistatic_hz"])
    mask = np.zeros(t.size, dtype=bool)
    last_id = max(s.t0_s + s.duration_s for s in ident.plan.of_kind("id"))
    for s in ident.plan.of_kind("id"):
        if q[0] * (1 - 1e-9) <= s.frequency_hz <= q[1] * (1 + 1e-9):
            mask |= (t >= s.t0_s) & (t < s.t0_s + s.duration_s)
    if not mask.any():
        raise IdentificationError(f"no identification segment inside the quasistatic range {q}")
    keep = t < last_id  # the margin runs come later: not needed for the memory
    return fit_preisach(rec.u[keep], rec.y[keep], n=n, rows=mask[keep], max_rows=max_rows)


#: loop delay of the ROS graph beyond the sampled loop's one period (s): the
#: controller's displacement -> command latency p99 measured by
#: ``phaser-ros bench loop`` (1113 us, loop input mode, docs/benchmarks.md),
#: rounded up -- a command that misses the actuator's next tick waits one more
#: period, which the margins must survive
ROS_EXTRA_DELAY_S = 0.0012


def design(ident: Identification, mode: str | None = "auto", model: Any = None,
           model_file: str = "", extra_delay_s: float = ROS_EXTRA_DELAY_S,
           all_modes: bool = False, log: Any = None, switch_safe: bool = True,
           **overrides: Any):
    """The one design procedure (:func:`~phaser_ros.core.design.design_controller`) on an identification.

    Used by ``phaser-ros identify``, ``phaser-ros compare`` and
    ``tools/make_configs.py`` alike.  The plan's design options (those of
    ``phaser-ros reproduce`` for a preset: operating range, nominal
    amplitude) are used unless overridden; ``mode='auto'`` (or None) returns the
    recommended mode -- the lowest objective among the searched ones; with a
    ``model`` (:func:`fit_model`) the objective is simulated on the identified
    model and the inverse-Preisach modes are designed too.  The margins are
    taken behind ``extra_delay_s`` of delay beyond one period (the ROS loop's),
    and by default (``switch_safe``) for every phaser the controller node can
    switch to live, so the written YAML is safe in any mode; ``compare``
    designs each mode at its own best (``switch_safe=False``).
    """
    from .design import design_controller
    from .transducer import PRESETS

    opts = dict(ident.plan.design)
    opts.update({k: v for k, v in overrides.items() if v is not None})
    opts.pop("mode", None)
    info = PRESETS.get(ident.plan.preset) if ident.plan.preset else None
    kwargs: dict[str, Any] = dict(rate_hz=ident.plan.fs_hz, band_hz=ident.plan.band_hz)
    lim = opts.pop("command_limit", None)
    if lim is not None:
        kwargs["command_limits"] = (-float(lim), float(lim))
    for key in ("operating_hz", "nominal_amplitude", "modes", "evaluation_hz", "output_range",
                "n_simulated", "elements"):
        if key in opts:
            kwargs[key] = opts.pop(key)
    if mode not in (None, "auto"):
        kwargs["mode"] = mode
    loops = [ident.loop_response] if ident.loop_response is not None else []
    return design_controller(ident.response, info, loop_responses=loops, model=model,
                             model_file=model_file, extra_delay_s=extra_delay_s,
                             all_modes=all_modes, log=log, switch_safe=switch_safe, **kwargs)


def offline_identification(preset: str, plan: ExcitationPlan | None = None, noise_std: float | None = None,
                           seed: int | None = 0) -> Identification:
    """The plan run offline on a simulated preset, analysed (the ROS run's reference)."""
    from .transducer import make_transducer

    plan = plan if plan is not None else default_plan(preset)
    plant = make_transducer(preset, fs_hz=plan.fs_hz, noise_std=noise_std, seed=seed)
    return analyse(simulate_plan(plant, plan), plan)



# ---------------------------------------------------------------------------
# pairing
# ---------------------------------------------------------------------------
def pair_samples(disp: Sequence[tuple[int, int, float]], applied: Sequence[tuple],
                 sent: Sequence[tuple[int, int, float, int]], start_ns: int | None, fs_hz: float,
                 source: str) -> Record:
    """Pair displacement samples with the commands applied at them (see "Pairing").

    Parameters
    ----------
    disp : sequence of (stamp_ns, receive_ns, value)
        The actuator's displacement samples.
    applied : sequence of (stamp_ns, value[, receive_ns])
        The actuator's echo of the applied command (may be empty).
    sent : sequence of (publish_ns, stamp_ns, value, segment)
        The commands published; a plan command's stamp is ``start_ns`` plus its
        time on the excitation's own clock, ``segment < 0`` for rest/ramp.
    start_ns : int
        ExcitationPlan start.
    fs_hz : float
        Nominal rate.

    Returns
    -------
    Record
        ``t`` is the excitation time of the applied command (s from the plan
        start): a sample at which the actuator held the previous command
        (same excitation time) is dropped and counted in ``stats['holds']``;
        only samples under plan commands are kept.
    """
    stats: dict[str, Any] = {"received": len(disp), "applied_received": len(applied),
                             "sent": len(sent)}
    empty = Record(np.zeros(0), np.zeros(0), np.zeros(0), fs_hz, source, stats)
    if start_ns is None or not disp or not sent:
        return empty
    d_st = np.array([a for a, _, _ in disp], dtype=np.int64)
    d_rx = np.array([b for _, b, _ in disp], dtype=np.int64)
    dv = np.array([v for _, _, v in disp], dtype=float)
    order = np.argsort(d_st, kind="stable")
    d_st, d_rx, dv = d_st[order], d_rx[order], dv[order]
    keep = np.concatenate([[True], np.diff(d_st) > 0])  # duplicate stamps
    d_st, d_rx, dv = d_st[keep], d_rx[keep], dv[keep]
    lat = (d_rx - d_st).astype(float)
    stats["latency_us_p5"] = float(np.percentile(lat, 5) / 1e3)
    stats["latency_us_p50"] = float(np.median(lat) / 1e3)
    stats["latency_us_p90"] = float(np.percentile(lat, 90) / 1e3)
    s_pub = np.array([p for p, _, _, _ in sent], dtype=np.int64)
    s_st = np.array([t for _, t, _, _ in sent], dtype=np.int64)
    s_val = np.array([v for _, _, v, _ in sent], dtype=float)
    s_seg = np.array([g for _, _, _, g in sent], dtype=np.int64)
    so = np.argsort(s_pub, kind="stable")
    s_pub, s_st, s_val, s_seg = s_pub[so], s_st[so], s_val[so], s_seg[so]
    n = d_st.size
    which = np.full(n, -1, dtype=np.int64)
    foreign = np.zeros(n, dtype=bool)  # an echoed command that was never sent
    echo = np.full(n, math.nan)  # the echoed value of such a command
    if applied:
        amap = {int(e[0]): float(e[1]) for e in applied}
        groups: dict[float, list[int]] = {}
        for i, v in enumerate(s_val.tolist()):
            groups.setdefault(v, []).append(i)
        pub_l = s_pub.tolist()
        for j, st in enumerate(d_st.tolist()):
            a = amap.get(st)
            if a is None:
                continue
            idx = groups.get(a)
            k = _bisect_indexed(pub_l, idx, st) if idx else -1
            if k >= 0:
                which[j] = idx[k]
            elif math.isfinite(a):
                foreign[j] = True
                echo[j] = a
        stats["pairing"] = "exact (applied-command echo, equal stamps)"
        stats["uncertain"] = 0
    else:
        # transport latency: median over the samples the receiver handled without backlog
        # (those within one nominal period of their stamp)
        fresh = lat[lat < 1e9 / fs_hz] if np.any(lat < 1e9 / fs_hz) else lat
        lat_est = float(np.median(fresh))
        spread = max(float(np.percentile(fresh, 75) - np.percentile(fresh, 25)), 20e3)
        arrive = s_pub.astype(float) + lat_est
        j = np.searchsorted(arrive, d_st.astype(float), side="left") - 1
        which = np.where(j >= 0, j, -1)
        jn = np.clip(j + 1, 0, arrive.size - 1)
        jc = np.clip(j, 0, arrive.size - 1)
        near = (np.abs(arrive[jn] - d_st) < spread) | (np.abs(d_st - arrive[jc]) < spread)
        stats["pairing"] = ("inferred (latest command published one transport latency before the "
                            f"stamp; latency {lat_est / 1e3:.0f} us)")
        stats["uncertain"] = int(np.sum((which >= 0) & near))
    wc = np.clip(which, 0, None)
    in_plan = (which >= 0) & (s_seg[wc] >= 0)
    kinds = np.where(in_plan, 0, np.where(which >= 0, 1, np.where(foreign, 2, 3)))
    mem: list = []
    departures_ns = command_departures(d_st, s_st[wc] - int(start_ns), kinds, 1e9 / fs_hz,
                                       memory=mem, values=echo)
    memory_t, memory_u = _memory_values(mem, s_st - int(start_ns), s_val, s_seg)
    applied_input = None
    if applied:
        applied_input = _applied_input(d_st, dv, kinds, s_st[wc] - int(start_ns),
                                       np.where(kinds == 2, echo, s_val[wc]), fs_hz)
    ok = in_plan & np.isfinite(dv)
    w = which[ok]
    tau_ns = s_st[w] - int(start_ns)
    y = dv[ok]
    first = np.concatenate([[True], np.diff(tau_ns) != 0])[:tau_ns.size]
    stats["holds"] = int(np.sum(~first))
    stats["paired"] = int(np.sum(first))
    stats["not_sent"] = int(np.sum(foreign))
    stats["departures"] = int(departures_ns.size)
    stats["stale_replies_skipped"] = stats.get("stale_replies_skipped", 0)
    return Record(tau_ns[first] * 1e-9, s_val[w][first], y[first], fs_hz, source, stats,
                  tau_ns[~first] * 1e-9, departures_ns * 1e-9, applied_input, memory_t,
                  memory_u)


def _memory_values(memory: list, tau_ns: np.ndarray, value: np.ndarray, seg: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``(memory_t, memory_u)`` of a :class:`Record` from :func:`command_departures`' list.

    A skip gives each plan command it passed over (``tau_ns``, ``value``,
    ``seg`` of every command sent), at its own excitation time.
    """
    plan = seg >= 0
    order = np.argsort(tau_ns[plan], kind="stable")
    pt, pv = tau_ns[plan][order], value[plan][order]
    ts: list[float] = []
    us: list[float] = []
    for kind, a, b in memory:
        if kind == "estimate":
            ts.append(a * 1e-9)
            us.append(float(b))
            continue
        i0, i1 = np.searchsorted(pt, [a, b], side="left")
        i1 = max(i1 + (i1 < pt.size and pt[i1] == b), i0)
        ts.extend((pt[i0:i1] * 1e-9).tolist())
        us.extend(pv[i0:i1].tolist())
    return np.asarray(ts, dtype=float), np.asarray(us, dtype=float)


def _applied_input(stamps_ns: np.ndarray, y: np.ndarray, kinds: np.ndarray, tau_ns: np.ndarray,
                   value: np.ndarray, fs_hz: float) -> AppliedInput:
    """The :class:`AppliedInput` of the echoed samples (``kinds`` as :func:`command_departures`).

    Plan commands (kind 0, holds included) count to their own excitation
    time; a command the actuator estimated (kind 2) to the last plan
    command's before it (none after rest or ramp commands: such samples are
    left out, as are those without an echo, kind 3).
    """
    cyc = cycle_indices(stamps_ns, 1e9 / fs_hz)
    tau = np.where(kinds == 0, tau_ns.astype(float), math.nan)
    # forward-fill the last plan sample's tau onto estimated commands, not across rest
    src = np.where((kinds == 0) | (kinds == 1), np.arange(kinds.size), -1)
    last = np.maximum.accumulate(src) if src.size else src
    est = (kinds == 2) & (last >= 0)
    est[est] &= kinds[last[est]] == 0
    tau[est] = tau_ns[last[est]].astype(float)
    keep = np.isfinite(tau) & np.isfinite(y) & np.isfinite(value)
    order = np.argsort(tau[keep], kind="stable")
    return AppliedInput(cyc[keep][order] / fs_hz, value[keep][order], y[keep][order],
                        tau[keep][order] * 1e-9)


def stamp_rate(stamps_ns: Sequence[float], nominal_hz: float | None = None) -> float:
    """The actuator's sample rate (Hz) from the stamps of a few consecutive samples.

    The median stamp difference, unless ``nominal_hz`` is given and at least
    a third of the differences lie within 30 % of its period: an actuator
    at that rate that skipped cycles or published a few late (a loaded
    machine: at start-up the loop of a 1 kHz actuator stalled for 105 ms
    and the median read 658 Hz), not one at another rate.
    """
    d = np.diff(np.sort(np.asarray(stamps_ns, dtype=float)))
    if nominal_hz:
        period = 1e9 / nominal_hz
        if np.mean(np.abs(d - period) < 0.3 * period) >= 1.0 / 3.0:
            return float(nominal_hz)
    med = float(np.median(d)) if d.size else 0.0
    return 1e9 / med if med > 0 else math.nan


def cycle_indices(stamps_ns: np.ndarray, period_ns: float, window: int = 64) -> np.ndarray:
    """The actuator cycle of each sorted sample stamp, on a grid fitted to the stamps.

    A stamp is its cycle's start plus a lateness (the time the cycle took to
    publish, a late wake-up): the grid's origin is the earliest
    ``stamp - k * period`` over the last ``window`` samples, which follows a
    clock that drifts against the nominal period, and a stamp up to 0.75
    period late is still its own cycle's.  Consecutive samples get distinct,
    increasing cycles (a late cycle caught up right after its successor's
    start is the next cycle, not the same one).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    out = np.zeros(stamps.size, dtype=np.int64)
    if not stamps.size:
        return out
    from collections import deque

    origins: deque = deque()  # (sample number, origin), increasing origins: a sliding minimum
    origin = float(stamps[0])
    k_prev = -1
    for i, st in enumerate(stamps.tolist()):
        k = max(math.floor((st - origin) / period_ns + 0.25), k_prev + 1)
        out[i] = k_prev = k
        o = st - k * period_ns
        while origins and origins[-1][1] >= o:
            origins.pop()
        origins.append((i, o))
        while origins[0][0] <= i - window:
            origins.popleft()
        origin = origins[0][1]
    return out


def command_departures(stamps_ns: np.ndarray, tau_ns: np.ndarray, kinds: np.ndarray,
                       sample_period_ns: float, memory: list | None = None,
                       values: np.ndarray | None = None) -> np.ndarray:
    """Excitation times (ns) at which the commands applied departed from the plan.

    Over the actuator's samples in stamp order, with ``kinds`` 0 (the plan
    command of excitation time ``tau_ns`` applied), 1 (a command outside the
    plan: rest, ramp), 2 (a command never sent: the actuator's estimate of a
    missing one) or 3 (unknown: no echo of the sample).  Between two plan
    samples the excitation must advance by as many samples as the actuator's
    cycles (:func:`cycle_indices`) -- a lost message leaves both gaps equal and
    is no departure; a hold (no advance), a skipped command (a larger advance)
    or a command never sent inside the plan is one, dated at the excitation
    time that was due (the sample after the last one in step; for a command
    never sent, its own cycle's): the samples it acts on start there, so a
    hold of a segment's last sample belongs to what follows it.  Rest
    commands between plan runs (an identify run's pause before re-measuring)
    start afresh, and a departure right before them (the last plan command
    held into the pause: the actuator takes the first rest command a cycle
    later) acts on no plan sample and is none.

    With a ``memory`` list, the departures that can change the hysteresis
    memory are appended to it: ``('skip', first_ns, last_ns)``, the
    excitation times of the plan samples the advance passed over (some may
    have been applied at cycles without an echo), and ``('estimate', tau_ns,
    value)`` for a command never sent (``values``: the echoed value of each
    sample).  A hold is none.
    """
    kinds = np.asarray(kinds)
    if not kinds.size:
        return np.zeros(0, dtype=np.int64)
    cyc = cycle_indices(stamps_ns, sample_period_ns).tolist()
    tau = np.asarray(tau_ns, dtype=np.int64).tolist()
    out: list[int] = []
    pending: list[int] = []  # kept once a plan sample follows (before rest they act on nothing)
    prev: tuple[int, int] | None = None  # (cycle, tau) of the last plan sample
    for i, (c, t, kind) in enumerate(zip(cyc, tau, kinds.tolist())):
        if kind == 1:
            prev = None
            pending.clear()
        elif prev is None or kind == 3:
            if kind == 0:
                prev = (c, t)
        elif kind == 2:
            due = prev[1] + int(round((c - prev[0]) * sample_period_ns))
            pending.append(due)
            if memory is not None and values is not None:
                memory.append(("estimate", due, float(values[i])))
        else:
            out.extend(pending)
            pending.clear()
            advance = int(round((t - prev[1]) / sample_period_ns))
            if advance != c - prev[0]:
                # from the sample after the last one in step on (what the departure acts on)
                pending.append(prev[1] + int(round(sample_period_ns)))
                if memory is not None and advance > c - prev[0]:
                    memory.append(("skip", prev[1] + int(round(sample_period_ns)),
                                   t - int(round(sample_period_ns))))
            prev = (c, t)
    out.extend(pending)
    return np.asarray(out, dtype=np.int64)


def _bisect_indexed(values: list, idx: list[int], x: int) -> int:
    """``bisect_left([values[i] for i in idx], x) - 1`` without building the list."""
    lo, hi = 0, len(idx)
    while lo < hi:
        mid = (lo + hi) // 2
        if values[idx[mid]] < x:
            lo = mid + 1
        else:
            hi = mid
    return lo - 1



def response_to_dict(resp: Any) -> dict[str, Any] | None:
    if resp is None:
        return None
    return {"amplitudes": np.asarray(resp.amplitudes).tolist(),
            "frequencies_hz": np.asarray(resp.frequencies_hz).tolist(),
            "gain": np.asarray(resp.gain).tolist(),
            "phase_deg": np.asarray(resp.phase_deg).tolist(),
            "fs_hz": resp.fs_hz}


def response_from_dict(d: dict[str, Any] | None):
    """:class:`~phaser_ros.core.identification.FrequencyResponse` from :func:`response_to_dict`."""
    from .identification import FrequencyResponse

    if d is None:
        return None
    return FrequencyResponse(np.asarray(d["amplitudes"], dtype=float),
                             np.asarray(d["frequencies_hz"], dtype=float),
                             np.asarray(d["gain"], dtype=float),
                             np.asarray(d["phase_deg"], dtype=float),
                             float(d.get("fs_hz", 0.0)))
