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
  band, monotonic ``phi(A)``, noise, lost samples);
* :func:`fit_model` (the inverse compensator's Preisach model) and
  :func:`design` -- the one design procedure
  (:func:`~phaser_ros.core.design.design_controller`) on an identification;
* :func:`offline_identification` -- a preset's plan run on the simulated
  transducer (the ROS run's reference);
* :func:`response_to_dict` / :func:`response_from_dict` -- a
  :class:`~phaser_ros.core.identification.FrequencyResponse` as JSON data;
  :func:`summary_dict` -- the whole identification (and its design) as JSON data.

How the ROS run excites, times and pairs is told in :mod:`phaser_ros.apps.identify`.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..jsonable import jsonable
from .excitation import ExcitationPlan, ExcitationSegment, default_plan

__all__ = [
    "IdentificationError",
    "Record",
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
    "command_departures",
    "margin_runs_to_remeasure",
    "response_to_dict",
    "response_from_dict",
    "summary_dict",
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
    plant_u, plant_y, plant_tau : ndarray
        The command sequence the plant saw, from the actuator's applied-command
        echo, one entry per echoed actuator tick in stamp order (holds, late
        commands and the actuator's own estimates included); the displacement
        at that tick (NaN where its sample was lost) and the excitation time
        ``t`` of the record row the tick is (NaN where it is none).  Empty
        without an echo (offline: ``u`` is then the whole sequence).  The
        Preisach fit follows the plant's memory on it (:func:`fit_model`).
    plant_cycle : ndarray
        The actuator cycle of each ``plant_u`` entry (:func:`cycle_indices`
        of the echo stamps): the grid on which departures are corrected
        (:mod:`phaser_ros.core.departures`).
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    fs_hz: float
    source: str = "offline"
    stats: dict = field(default_factory=dict)
    held_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    disturbed_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    plant_u: np.ndarray = field(default_factory=lambda: np.zeros(0))
    plant_y: np.ndarray = field(default_factory=lambda: np.zeros(0))
    plant_tau: np.ndarray = field(default_factory=lambda: np.zeros(0))
    plant_cycle: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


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
    the same amplitude and frequency (a re-measurement, see :func:`analyse`).
    With the actuator's echo, a margin segment above the band has its
    departures' modelled response taken out of the output
    (:mod:`phaser_ros.core.departures`): ``corrected`` departures so
    estimated through, ``correction`` the first harmonic taken out over the
    measured one, and ``disturbed`` counts only what that cannot take out
    (a shift of the excitation against the ticks, a run without a model, a
    correction above ``departures.max_correction``); ``memory`` the
    departures in the segment that can change the hysteresis memory (a
    skipped or an estimated command; None without the echo: all can), the
    ones carried on along a run (:func:`_carry_departures`).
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
    corrected: int = 0
    correction: float = 0.0
    memory: int | None = None
    holds_are_input: bool = False

    @property
    def drop_fraction(self) -> float:
        """Missing (and, without the echo, held) samples over the expected ones (may exceed 1).

        A hold (the actuator applying the previous command again because the
        next one came late) is counted with the losses unless
        ``holds_are_input``: it is harmless for a rate-independent hysteresis
        but, inferred by time, distorts what the plant's own dynamics see
        (a resonance rings, the phase shifts by tenths of a degree at 10 %
        holds on the piezo at 10 Hz).  With the actuator's echo an
        identification window's holds are known input (``holds_are_input``,
        :func:`_results`): in the offline twin of a 1 kHz piezo run, 18 %
        holds in bursts moved the window's phase by 0.019 deg; they are
        bounded by :data:`MAX_HOLD_FRACTION`.
        """
        if not self.expected:
            return 1.0
        held = 0 if self.holds_are_input else self.held
        return (max(0, self.expected - self.received) + held) / self.expected

    @property
    def hold_fraction(self) -> float:
        """Held ticks over the expected samples (0 if none expected)."""
        return self.held / self.expected if self.expected else 0.0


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


def _segment_result(seg: ExcitationSegment, t: np.ndarray, u: np.ndarray, y: np.ndarray,
                    fs: float, held_t: np.ndarray | None = None,
                    disturbed_t: np.ndarray | None = None) -> SegmentResult:
    a, b = seg.window_s
    i0, i1 = np.searchsorted(t, [a - 1e-9, b - 1e-9])
    # the plan's sample instants k / fs inside the window (same tolerance as above)
    expected = max(0, math.ceil((b - 1e-9) * fs) - math.ceil((a - 1e-9) * fs))
    n = i1 - i0
    held = _count_in(held_t, a, b)
    disturbed = _count_in(disturbed_t, seg.t0_s, seg.t0_s + seg.duration_s)
    if n < 8:
        return SegmentResult(seg, math.nan, math.nan, math.inf, expected, int(n), math.nan,
                             math.nan, held, disturbed)
    ts, us, ys = t[i0:i1], u[i0:i1], y[i0:i1]
    U, Y, ry = _window_harmonics(ts, us, ys, seg.frequency_hz, fs)
    if abs(U) == 0.0:
        return SegmentResult(seg, math.nan, math.nan, math.inf, expected, int(n), math.nan,
                             math.nan, held, disturbed)
    gain, phase, std = _response(U, Y, ry, n)
    return SegmentResult(seg, gain, phase, std, expected, int(n), float(ys.min()),
                         float(ys.max()), held, disturbed)


def _window_harmonics(ts: np.ndarray, us: np.ndarray, ys: np.ndarray, f: float, fs: float
                      ) -> tuple[complex, complex, float]:
    """``(U1, Y1, rms residual of y)``: the lock-in of one window, y with up to 10 harmonics."""
    U, _ = lockin(ts, us, f)
    n_h = max(1, min(10, int(0.5 * fs / f) - 1, (ts.size - 2) // 2 - 1))
    Y, ry = lockin(ts, ys, f, harmonics=n_h)
    return U, Y, ry


def _response(U: complex, Y: complex, ry: float, n: int) -> tuple[float, float, float]:
    """``(gain, phase_deg, phase_std_deg)`` of ``Y / U`` over ``n`` samples."""
    r = Y / U
    phase = math.degrees(math.atan2(r.imag, r.real))
    std = math.degrees(ry / (abs(Y) * math.sqrt(n / 2.0))) if abs(Y) > 0 else math.inf
    return abs(r), phase, std


def _results(record: Record, plan: ExcitationPlan, kinds: tuple[str, ...] = ("id", "margin")
             ) -> list[SegmentResult]:
    """:func:`_segment_result` of the plan's segments of ``kinds``, margin departures judged.

    With the actuator's echo the margin segments above the band are
    estimated through their departures on the actuator's ticks
    (:func:`phaser_ros.core.departures.window_estimate`); ``disturbed`` then
    counts the departures of a window that cannot be so estimated, and only
    those are carried on along the run (:func:`_carry_departures`).
    """
    from .departures import MAX_AMBIGUITY, max_correction, plant_grid, run_models, window_estimate

    t, u, y, fs = record.t, record.u, record.y, record.fs_hz
    order = np.argsort(t, kind="stable")
    t, u, y = t[order], u[order], y[order]
    held_t = np.sort(np.asarray(record.held_t, dtype=float))
    dist_t = np.sort(np.asarray(record.disturbed_t, dtype=float))
    grid = plant_grid(record, plan) if record.plant_u.size else None
    models = run_models(grid, plan, fs) if grid is not None else {}
    top = plan.band_hz[1] * (1 + 1e-9)
    results = []
    for seg in plan.segments:
        if seg.kind not in kinds:
            continue
        r = _segment_result(seg, t, u, y, fs, held_t, dist_t)
        # with the echo, the holds of an identification window, or of a margin window slow
        # enough to be judged like one (_wipes), are input it was measured with
        r.holds_are_input = grid is not None and (seg.kind == "id" or _wipes(seg, fs))
        if grid is not None and seg.kind == "margin":
            r.memory = _count_in(grid.memory_t, seg.t0_s, seg.t0_s + seg.duration_s)
        model = models.get(float(seg.amplitude)) if (
            seg.kind == "margin" and seg.frequency_hz > top) else None
        # departures whose ring-down reaches the window: in the segment or before it
        has_model = model is not None and model.b is not None
        n_span = r.disturbed + (_count_in(dist_t, seg.t0_s - model.ring_ticks / fs, seg.t0_s)
                                if has_model else 0)
        if n_span and has_model:
            r.disturbed = n_span  # unless estimated through (below)
            est = window_estimate(seg, grid, model, plan, fs)
            if not est.reason and est.t.size >= 8 and est.ambiguity <= MAX_AMBIGUITY:
                f = seg.frequency_hz
                U, Y, ry = _window_harmonics(est.t, est.u, est.y, f, fs)
                D, _ = lockin(est.t, est.y_dev, f)
                if abs(U) > 0 and abs(Y) > 0 and abs(D) <= max_correction(f, fs) * abs(Y):
                    r.gain, r.phase_deg, r.phase_std_deg = _response(U, Y, ry, est.t.size)
                    r.y_min, r.y_max = float(est.y.min()), float(est.y.max())
                    r.corrected, r.correction, r.disturbed = est.departures, abs(D) / abs(Y), 0
                    # its held ticks are part of the input it was estimated with: only the
                    # ticks without a displacement are lost
                    r.received, r.held = min(r.expected, int(est.t.size)), 0
        results.append(r)
    _carry_departures(results, fs)
    return results


def _margin_key(seg: ExcitationSegment) -> tuple[float, float]:
    return (float(seg.amplitude), float(seg.frequency_hz))


#: a margin segment with at least this many samples per period reaches its amplitude (within
#: cos(pi / 8)) and wipes the hysteresis memory a departure left before it
WIPE_SAMPLES_PER_PERIOD = 8


def _wipes(seg: ExcitationSegment, fs: float) -> bool:
    return seg.frequency_hz * WIPE_SAMPLES_PER_PERIOD <= fs


def _carry_departures(results: list[SegmentResult], fs: float) -> None:
    """Count a margin segment's departures on into the later segments of its run, in place.

    A run here is back-to-back margin segments of one amplitude (a copy
    played later is a run of its own).  Near Nyquist the sampled sine does
    not wipe the hysteresis memory a departure left: offline on the piezo at
    250 Hz one skipped command in the 60 Hz segment moved the 100 Hz phase
    by 8 deg and the 120 Hz gain by 23 %, segments that themselves followed
    the plan.  A segment of :data:`WIPE_SAMPLES_PER_PERIOD` samples per period
    or more is not judged by its departures (a hold there errs by at most
    ``2 pi A / 8`` in one sample; offline one skipped command in the 20 Hz
    window left the design and the later cells as they were) and passes
    nothing on -- it is judged like the identification grid, by its lost or
    held samples; so is the next run, at another amplitude (0.14 deg).
    """
    carried, prev = 0, None
    for r in results:
        seg = r.segment
        if seg.kind != "margin":
            carried, prev = 0, None
            continue
        if prev is None or prev.amplitude != seg.amplitude or abs(
                prev.t0_s + prev.duration_s - seg.t0_s) > 1e-9:
            carried = 0
        if _wipes(seg, fs):
            # slow enough to be judged like the identification grid (lost or held samples):
            # its own later periods wipe what a departure in it left
            r.disturbed = carried = 0
        else:
            # with the echo only what can change the hysteresis memory is passed on (a
            # hold, the excitation paused, applies no new value: r.memory)
            own = r.disturbed
            r.disturbed = own + carried
            carried += own if r.memory is None else r.memory
        prev = seg


def _choose_margin_runs(results: list[SegmentResult]) -> None:
    """Mark one measurement per margin (amplitude, frequency) as used, in place.

    The first with data and no departure from the plan; failing that, the one
    with data and the fewest departures (the earliest of equals).
    """
    groups: dict[tuple[float, float], list[SegmentResult]] = {}
    for r in results:
        if r.segment.kind == "margin":
            groups.setdefault(_margin_key(r.segment), []).append(r)
    for rs in groups.values():
        with_data = [r for r in rs if math.isfinite(r.phase_deg)]
        best = min(with_data or rs, key=lambda r: r.disturbed)
        for r in rs:
            r.used = r is best


def margin_runs_to_remeasure(record: Record, plan: ExcitationPlan) -> list[ExcitationSegment]:
    """The margin segments to play again: none when every margin run has a clean measurement.

    A margin (amplitude, frequency) is clean when one of its measurements
    followed the plan over the whole segment (settling included: the
    resonance rings on) and over its run's segments before it (the
    hysteresis memory, :func:`_carry_departures`), and its window holds
    enough samples for the lock-in.
    Near the resonance one held or skipped command in a 4-period window
    moves the loop response the design's stability margins rest on: offline
    on the piezo at 250 Hz, one skipped command in the 120 Hz window turned
    a design with M 0.0022 into an unstable one (docs/identify-and-compare.md).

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
        if r.disturbed == 0 and math.isfinite(r.phase_deg):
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
    _choose_margin_runs(results)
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


#: with the echo, an identification window (or a margin window of 8+ samples per period) is
#: refused above this fraction of its ticks held (known input, not losses:
#: SegmentResult.drop_fraction). Not for the lock-in (in the offline twin of the quick piezo
#: plan at 1 kHz, holds in bursts of 4 over the identification grid, worst windows 18.0 / 23.5
#: / 46.5 % held: phases within 0.019 / 0.045 / 0.072 deg; over those margin windows, 2.5-25 %
#: held: within 0.73 % and 0.92 deg, at 89 Hz) nor, since the fit's smoothing 1, for the Preisach
#: fit, which leaves each hold's transient out (3950 / 3160 / 1801 of 6000 rows; closed-loop M,
#: compare --config, +0.99 / +1.50 / +2.66 % from the clean run's; -6.4 / +57 / +112 % at the
#: former 1e-2): a conservative bound on a window whose excitation is mostly held
MAX_HOLD_FRACTION = 0.2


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


#: the remedy a margin refusal names when its caller knows no better one
MARGIN_REMEDY = ("rerun with the commands sent ahead (identify's default lead, the actuator at "
                 "command_queue:=512) or with real-time priority (identify "
                 "--rt-priority 50, the actuator at rt_priority:=50)")


def check(ident: Identification, *, flat_tol_deg: float = 1.0, max_drop_percent: float = 5.0,
          max_phase_std_deg: float = 0.25, monotonic_tol_deg: float | None = None,
          nominal_amplitude: float | None = None, max_uncertain_percent: float = 5.0,
          min_margin_fraction: float | None = 0.3, max_margin_departures: int = 0,
          margin_remedy: str = MARGIN_REMEDY) -> dict[str, Any]:
    """Consistency checks of an identification; ``{'ok': bool, 'problems': [...], ...}``.

    * **drops**: in every analysed window at most ``max_drop_percent`` of the
      expected samples missing (windows under :data:`MIN_DROP_WINDOW` samples
      pooled per run);
    * **margin runs followed the plan**: in each margin run the design uses, at
      most ``max_margin_departures`` departures of the applied command
      sequence from the plan (held, skipped or actuator-estimated commands,
      settling included; see :func:`margin_runs_to_remeasure` for why); the
      refusal summarises (how many cells, the worst three, ``margin_remedy``)
      and ``out['margin_departed']`` lists every departed cell;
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
            "lost; rerun with the commands sent ahead (identify's default lead, an actuator "
            "with a command_queue), on a quieter machine (or with --rt-priority), or lower "
            "the rate")
    as_input = [r for r in ident.results if r.holds_are_input and r.expected >= MIN_DROP_WINDOW]
    worst_hold = max(as_input, key=lambda r: r.hold_fraction, default=None)
    out["max_hold_percent"] = 0.0 if worst_hold is None else 100.0 * worst_hold.hold_fraction
    if worst_hold is not None and worst_hold.hold_fraction > MAX_HOLD_FRACTION:
        seg_h = worst_hold.segment
        problems.append(
            f"too many holds: {out['max_hold_percent']:.1f} % of the ticks held in the window "
            f"A={seg_h.amplitude:g}, f={seg_h.frequency_hz:g} Hz ({worst_hold.held} held, "
            f"{worst_hold.expected} expected; limit {100 * MAX_HOLD_FRACTION:g} %) -- the "
            "commands reached the actuator late; rerun with the commands sent ahead "
            "(identify's default lead, an actuator with a command_queue), on a quieter "
            "machine (or with --rt-priority), or lower the rate")
    used_margins = [r for r in ident.results if r.segment.kind == "margin" and r.used]
    departed = [r for r in used_margins if r.disturbed > max_margin_departures]
    out["margin_departures"] = int(sum(r.disturbed for r in used_margins))
    first_of: dict[tuple[float, float], SegmentResult] = {}
    for r in ident.results:
        if r.segment.kind == "margin":
            first_of.setdefault(_margin_key(r.segment), r)
    # the (amplitude, frequency) whose used measurement is a re-measurement
    out["margin_remeasured"] = sorted(_margin_key(r.segment) for r in used_margins
                                      if first_of[_margin_key(r.segment)] is not r)
    out["margin_departed"] = []
    if departed:
        runs = {_margin_key(r.segment): 0 for r in departed}
        for r in ident.results:
            if r.segment.kind == "margin" and _margin_key(r.segment) in runs:
                runs[_margin_key(r.segment)] += 1
        # details in the JSON (checks.margin_departed), a summary in the refusal
        out["margin_departed"] = [
            {"amplitude": r.segment.amplitude, "frequency_hz": r.segment.frequency_hz,
             "departures": r.disturbed, "measurements": runs[_margin_key(r.segment)]}
            for r in sorted(departed, key=lambda r: (-r.disturbed, -r.segment.frequency_hz))]
        worst = out["margin_departed"][:3]
        f_all = [d["frequency_hz"] for d in out["margin_departed"]]
        n_cells = len(used_margins)
        problems.append(
            f"margin runs off the plan: {len(departed)} of {n_cells} margin cells "
            f"({min(f_all):g}-{max(f_all):g} Hz) departed from the plan in every measurement "
            f"(limit {max_margin_departures} departures; worst "
            + ", ".join(f"A={d['amplitude']:g} f={d['frequency_hz']:g} Hz: {d['departures']} "
                        f"(best of {d['measurements']} measurements)" for d in worst)
            + "; all in the JSON, checks.margin_departed) -- held, skipped or estimated "
            f"commands near the resonance move the stability margins; {margin_remedy}")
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
#: rows left out of the Preisach fit after each departure of the applied
#: commands from the plan (s): the plant's transient is not rate-independent.
#: Measured on a ROS run of the simulated piezo at 250 Hz (its 200 Hz
#: resonance rings for about 0.1 s after an estimated command): with 0.2 s
#: the model's closed-loop M came within 2 % of the offline fit's; with none,
#: 58 % above it.
DEPARTURE_SETTLE_S = 0.2


def _after_departures(ident: Identification, rows: np.ndarray, settle_s: float) -> np.ndarray:
    """The record rows in a departure's transient (from half a tick before it), as a mask.

    With the actuator's echo and a model of the plant's dynamics (the margin
    runs' ARX fits, :func:`phaser_ros.core.departures.run_models`), a
    departure's transient lasts while its modelled ring -- its kick (twice
    the largest command step beside it, input units) times
    :func:`~phaser_ros.core.departures.ring_envelope` -- exceeds
    :data:`~phaser_ros.core.departures.FIT_RING_TOL` of the largest
    ``|command|`` of ``rows``, at most ``settle_s``; otherwise ``settle_s``.
    """
    rec = ident.record
    t, u, fs = rec.t, rec.u, rec.fs_hz
    deps = np.sort(np.concatenate([rec.held_t, rec.disturbed_t]))
    out = np.zeros(t.size, dtype=bool)
    if not deps.size or not t.size:
        return out
    span = np.full(deps.size, float(settle_s))
    env = None
    if rec.plant_u.size:
        from .departures import FIT_RING_TOL, plant_grid, ring_envelope, run_models

        env = ring_envelope(run_models(plant_grid(rec, ident.plan), ident.plan, fs).values())
    if env is not None and rows.any():
        tol = FIT_RING_TOL * float(np.max(np.abs(u[rows])))
        i = np.clip(np.searchsorted(t, deps), 1, max(1, t.size - 2))
        step = np.abs(np.diff(u))
        kick = 2.0 * np.maximum(step[np.clip(i - 1, 0, step.size - 1)],
                                step[np.clip(i, 0, step.size - 1)])
        # the first tick at which the ring is below tol (env is non-increasing)
        with np.errstate(divide="ignore"):
            limit = np.where(kick > 0, tol / kick, np.inf)
        n = np.searchsorted(-env, -limit, side="left")
        span = np.minimum(n / fs, settle_s)
    i0 = np.searchsorted(t, deps - 0.5 / fs, side="right")
    i1 = np.searchsorted(t, deps + span, side="left")
    cover = np.zeros(t.size + 1, dtype=np.int64)
    np.add.at(cover, i0, 1)
    np.add.at(cover, i1, -1)
    return np.cumsum(cover[:-1]) > 0


def fit_model(ident: Identification, quasistatic_hz: tuple[float, float] | None = None,
              n: int = 24, max_rows: int = 6000, settle_s: float = DEPARTURE_SETTLE_S):
    """Fit the inverse compensator's Preisach model to the identification record.

    Uses the samples of the identification segments whose frequency lies in
    the quasistatic range (rate-independent behaviour), after the
    conditioning cycle, except those in the transient of a departure of the
    applied commands from the plan (a hold, a skipped or an estimated
    command: ``Record.held_t``, ``Record.disturbed_t``): ``settle_s`` (s)
    after it, or with the echo as long as its modelled ring lasts
    (:func:`_after_departures`, at most ``settle_s``).  The
    hysteresis memory follows the commands the plant saw
    (``Record.plant_u``) where the actuator echoed them.  See
    :func:`phaser_ros.core.inverse.fit_preisach`.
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
    mask &= ~_after_departures(ident, mask, settle_s)
    if not mask.any():
        raise IdentificationError(
            "no quasistatic sample is left outside the transients of the departures from "
            f"the plan (a hold, a skipped or an estimated command; at most {settle_s:g} s "
            "each)")
    # the rows: those of the plan's own selection (_plan_rows) that the record has and keeps,
    # so that a row lost or left out drops that row and moves no other
    picked = np.isin(np.round(t * rec.fs_hz).astype(np.int64), _plan_rows(ident.plan, q, max_rows))
    mask &= picked
    if rec.plant_u.size:
        # the memory of the sequence the plant saw: a command the actuator
        # estimated or held moves the hysteresis state the rows are fitted to
        tau = rec.plant_tau
        rows = np.zeros(tau.size, dtype=bool)
        r = np.flatnonzero(np.isfinite(tau))
        pos = np.clip(np.searchsorted(t, tau[r]), 0, max(t.size - 1, 0))
        rows[r] = (t[pos] == tau[r]) & mask[pos]  # the record's rows are the plant's ticks
        late = np.isfinite(tau) & (tau >= last_id)
        end = int(np.argmax(late)) if late.any() else tau.size
        y = np.where(np.isfinite(rec.plant_y), rec.plant_y, 0.0)  # only rows are fitted
        return fit_preisach(rec.plant_u[:end], y[:end], n=n, rows=rows[:end],
                            max_rows=max(max_rows, int(rows[:end].sum())))
    keep = t < last_id  # the margin runs come later: not needed for the memory
    return fit_preisach(rec.u[keep], rec.y[keep], n=n, rows=mask[keep],
                        max_rows=max(max_rows, int(mask[keep].sum())))


def _plan_rows(plan: ExcitationPlan, q: tuple[float, float], max_rows: int) -> np.ndarray:
    """Sample numbers (``k`` of ``k / fs_hz``) of the Preisach fit's rows on the plan itself.

    The quasistatic identification samples after the conditioning, at most
    ``max_rows`` evenly spaced, as :func:`~phaser_ros.core.inverse.fit_preisach`
    chooses them on the offline record (:func:`fit_model` keeps those the record
    has).  Offline on the piezo at 1 kHz with 0.3 % of the commands late, the
    design's M came 8.9 % below the clean one's with the rows chosen evenly
    among those left (each dropped row moved every later one) and
    (figure in docs/identify-and-compare.md) with these.
    """
    from .inverse import select_fit_rows

    tk = plan.samples()
    last_id = max(s.t0_s + s.duration_s for s in plan.of_kind("id"))
    tk = tk[tk < last_id]
    u, _ = plan.commands(tk)
    mask = np.zeros(tk.size, dtype=bool)
    for s in plan.of_kind("id"):
        if q[0] * (1 - 1e-9) <= s.frequency_hz <= q[1] * (1 + 1e-9):
            mask |= (tk >= s.t0_s) & (tk < s.t0_s + s.duration_s)
    return select_fit_rows(u, mask, max_rows)[0]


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
    period = 1e9 / fs_hz
    in_plan_sent = s_seg >= 0
    # commands sent ahead of their ticks (identify --lead-ms: each stamped for its tick, the
    # stamp logged as that tick's deadline) are paired by that stamp, not by publication
    ahead = bool(in_plan_sent.any()) and float(
        np.median((s_st - s_pub)[in_plan_sent])) > 2 * period
    stats["commands_sent_ahead"] = ahead
    so = np.lexsort((s_pub, s_st)) if ahead else np.argsort(s_pub, kind="stable")
    s_pub, s_st, s_val, s_seg = s_pub[so], s_st[so], s_val[so], s_seg[so]
    n = d_st.size
    which = np.full(n, -1, dtype=np.int64)
    foreign = np.zeros(n, dtype=bool)  # an echoed command that was never sent
    if applied:
        amap = {int(e[0]): float(e[1]) for e in applied}
        groups: dict[float, list[int]] = {}
        for i, v in enumerate(s_val.tolist()):
            groups.setdefault(v, []).append(i)
        key_l = (s_st if ahead else s_pub).tolist()
        shift = int(period // 2) if ahead else 0  # a displacement is stamped after its tick
        val_l = s_val.tolist()
        last_q = -1  # ahead: the commands are applied in their order (one per tick, or held)
        for j, st in enumerate(d_st.tolist()):
            a = amap.get(st)
            if a is None:
                continue
            idx = groups.get(a)
            q = -1
            if idx and ahead:
                # the command stamped for this tick; a tick run late (a caught-up stall) may
                # find later ticks' commands stamped before it, and a plan repeats its values
                # (a sine's samples about its peak): then in order -- the next command, else
                # the last one again (a hold), else the first of that value after them (a skip)
                k = _bisect_indexed(key_l, idx, st + shift)
                if k >= 0 and key_l[idx[k]] > st - period:
                    q = idx[k]
                else:
                    for cand in (last_q + 1, last_q):
                        if (0 <= cand < len(val_l) and val_l[cand] == a
                                and key_l[cand] < st + shift):
                            q = cand
                            break
                    else:
                        m = bisect.bisect_left(idx, last_q + 2)
                        if m < len(idx) and key_l[idx[m]] < st + shift:
                            q = idx[m]
            if q < 0 and idx:
                k = _bisect_indexed(key_l, idx, st + shift)
                q = idx[k] if k >= 0 else -1
            if q >= 0:
                which[j] = q
                last_q = q
            elif math.isfinite(a):
                foreign[j] = True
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
    departures_ns = command_departures(d_st, s_st[wc] - int(start_ns), kinds, 1e9 / fs_hz)
    ok = in_plan & np.isfinite(dv)
    w = which[ok]
    tau_ns = s_st[w] - int(start_ns)
    y = dv[ok]
    first = np.concatenate([[True], np.diff(tau_ns) != 0])
    stats["holds"] = int(np.sum(~first))
    stats["paired"] = int(np.sum(first))
    stats["not_sent"] = int(np.sum(foreign))
    stats["departures"] = int(departures_ns.size)
    stats["stale_replies_skipped"] = stats.get("stale_replies_skipped", 0)
    plant = (_plant_sequence(amap, d_st, dv, d_st[ok][first], tau_ns[first], 1e9 / fs_hz)
             if applied else ())
    return Record(tau_ns[first] * 1e-9, s_val[w][first], y[first], fs_hz, source, stats,
                  tau_ns[~first] * 1e-9, departures_ns * 1e-9, *plant)


def _plant_sequence(amap: dict[int, float], d_st: np.ndarray, dv: np.ndarray,
                    row_st: np.ndarray, row_tau_ns: np.ndarray, period_ns: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(plant_u, plant_y, plant_tau, plant_cycle)`` of :class:`Record` from the echo.

    ``amap``: the echo, ``stamp -> applied``.

    ``d_st``/``dv``: the sorted displacement stamps and values; ``row_st``/
    ``row_tau_ns``: the stamps and excitation times (ns) of the record rows.
    """
    a_st = np.array(sorted(s for s, v in amap.items() if math.isfinite(v)), dtype=np.int64)
    u = np.array([amap[s] for s in a_st.tolist()], dtype=float)
    y = np.full(a_st.size, math.nan)
    tau = np.full(a_st.size, math.nan)
    if a_st.size and d_st.size:
        pos = np.clip(np.searchsorted(d_st, a_st), 0, d_st.size - 1)
        hit = d_st[pos] == a_st
        y[hit] = dv[pos[hit]]
        rpos = np.clip(np.searchsorted(a_st, row_st), 0, a_st.size - 1)
        rhit = a_st[rpos] == row_st  # every row was paired through the echo
        tau[rpos[rhit]] = row_tau_ns[rhit] * 1e-9
    return u, y, tau, cycle_indices(a_st, period_ns)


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
                       sample_period_ns: float) -> np.ndarray:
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
    """
    kinds = np.asarray(kinds)
    if not kinds.size:
        return np.zeros(0, dtype=np.int64)
    cyc = cycle_indices(stamps_ns, sample_period_ns).tolist()
    tau = np.asarray(tau_ns, dtype=np.int64).tolist()
    out: list[int] = []
    pending: list[int] = []  # kept once a plan sample follows (before rest they act on nothing)
    prev: tuple[int, int] | None = None  # (cycle, tau) of the last plan sample
    for c, t, kind in zip(cyc, tau, kinds.tolist()):
        if kind == 1:
            prev = None
            pending.clear()
        elif prev is None or kind == 3:
            if kind == 0:
                prev = (c, t)
        elif kind == 2:
            pending.append(prev[1] + int(round((c - prev[0]) * sample_period_ns)))
        else:
            out.extend(pending)
            pending.clear()
            if int(round((t - prev[1]) / sample_period_ns)) != c - prev[0]:
                # from the sample after the last one in step on (what the departure acts on)
                pending.append(prev[1] + int(round(sample_period_ns)))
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


def summary_dict(ident: Identification, checks: dict, config: Any = None, model: Any = None
                 ) -> dict[str, Any]:
    """The identification as JSON data: what ``phaser-ros identify --json`` writes (and
    ``compare --config`` reads back), ``tools/make_configs.py`` too."""
    out = {"source": ident.record.source, "plan": ident.plan.to_dict(),
           "transport": ident.record.stats, "checks": checks,
           "response": response_to_dict(ident.response),
           "loop_response": response_to_dict(ident.loop_response),
           "phase_std_deg": np.asarray(ident.phase_std_deg).tolist(),
           "segments": [dict(index=r.segment.index, kind=r.segment.kind,
                             amplitude=r.segment.amplitude, frequency_hz=r.segment.frequency_hz,
                             gain=r.gain, phase_deg=r.phase_deg, phase_std_deg=r.phase_std_deg,
                             expected=r.expected, received=r.received, held=r.held,
                             drop_percent=100 * r.drop_fraction, departures=r.disturbed,
                             used=r.used, t0_s=r.segment.t0_s, y_min=r.y_min, y_max=r.y_max)
                        for r in ident.results]}
    if config is not None:
        out["config"] = config.to_ros_params("controller")["controller"]["ros__parameters"]
        out["design_notes"] = config.notes
    if model is not None:
        out["preisach_model"] = model.to_dict()
    return jsonable(out)
