"""Excitation plans for identifying an actuator: stepped-sine segments, their labels, the preset grids.

* :class:`ExcitationSegment`, :class:`ExcitationPlan` -- a chain of segments
  ``A sin(2 pi f (t - t0))`` (conditioning, identification grid, margin runs,
  precondition excursions), sampled or evaluated at any time;
* :func:`segment_label` / :func:`parse_label` -- the ``header.frame_id`` each
  identify command carries, so a bag of the run can be analysed again;
* :func:`custom_plan`, :func:`default_plan` -- a user's grid, or the preset's
  (the grids of :class:`ExperimentPlan`, :data:`FULL`, :data:`QUICK`, which
  ``phaser-ros reproduce`` uses too);
* :func:`round_rate` -- a measured sample rate rounded to a nominal one.

No ROS here; :mod:`phaser_ros.core.actuator_id` analyses what a plan gave.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..jsonable import jsonable

__all__ = [
    "ExcitationSegment",
    "ExcitationPlan",
    "ExperimentPlan",
    "FULL",
    "QUICK",
    "segment_label",
    "parse_label",
    "custom_plan",
    "default_plan",
    "round_rate",
    "with_repeats",
    "LABEL_PREFIX",
]


@dataclass(frozen=True)
class ExperimentPlan:
    """Sizes of the reproduction (the full one, or a reduced one for tests).

    Attributes
    ----------
    sma_id_hz : tuple of float
        SMA identification frequencies (Hz), inside the band.
    sma_lf_points, sma_hf_points : int
        Log-spaced frequencies of the SMA margin runs (at the nominal amplitude,
        a third of the command limit and the command limit) inside the band
        and above it.
    sma_periods : int
        Periods per SMA test run (the first loop is dropped; >= 5 so that the
        chatter analysis has bins between the harmonics).
    sma_bw_points : int
        Frequencies of each SMA bandwidth sweep.
    piezo_id_hz : tuple of float
        PZT identification frequencies (Hz).
    piezo_lf_points, piezo_hf_points : int
        Log-spaced frequencies of the PZT margin runs inside the band and above
        it (plus a dense grid around the resonance).
    piezo_point_periods : int
        Periods of each PZT point test (the first loop is dropped).
    fig18_periods : int
        Whole periods per Fig. 18 plateau (>= 3).
    fig18_hz : (float, float)
        First and last plateau frequency (Hz), log-spaced in between.
    continuous_s : float
        Duration of the continuous Fig. 18 signal (s).
    piezo_amplitudes : tuple of int or None
        Indices of the preset amplitudes to identify (None: all).
    """

    sma_id_hz: tuple = (0.01, 0.02, 0.05, 0.1)
    sma_lf_points: int = 5
    sma_hf_points: int = 24
    sma_periods: int = 5
    sma_bw_points: int = 16
    piezo_id_hz: tuple = (0.1, 0.3, 1.0, 3.0, 10.0)
    piezo_lf_points: int = 5
    piezo_hf_points: int = 30
    piezo_point_periods: int = 5
    fig18_periods: int = 3
    fig18_hz: tuple = (0.5, 2.0)
    continuous_s: float = 20.0
    piezo_amplitudes: tuple | None = None


#: the grids ``phaser-ros reproduce`` (and the preset identify plans) use
FULL = ExperimentPlan()
#: a reduced plan for the tests (seconds): fewer frequencies and periods
QUICK = ExperimentPlan(sma_id_hz=(0.02, 0.05), sma_lf_points=3, sma_hf_points=14, sma_periods=5,
             sma_bw_points=8, piezo_id_hz=(0.3, 1.0, 3.0), piezo_lf_points=3,
             piezo_hf_points=16, piezo_point_periods=3,
             fig18_periods=3, fig18_hz=(1.0, 3.0), continuous_s=6.0,
             piezo_amplitudes=(0, 2, 4, 6))


LABEL_PREFIX = "phaser_ros.identify"
KINDS = ("condition", "id", "margin", "precondition")

#: shape of a precondition segment (fractions of its duration): ramp down, hold, ramp up, rest
_PRE_SHAPE = (0.125, 0.5, 0.625)


# ---------------------------------------------------------------------------
# plan
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ExcitationSegment:
    """One stepped-sine segment ``A sin(2 pi f (t - t0))`` of a plan.

    Attributes
    ----------
    index : int
        Position in the plan.
    kind : {'condition', 'id', 'margin', 'precondition'}
        Conditioning cycle (not analysed), identification grid cell, margin
        run (stability data for the design), or a precondition excursion
        (not analysed): a smooth move to ``-amplitude``, a hold there, a
        smooth return to zero and a rest, over ``1 / frequency_hz`` seconds
        (``_PRE_SHAPE``) -- it puts a hysteretic actuator into negative
        saturation and back at rest, the state a fresh simulated SMA starts in.
    amplitude : float
        Peak command (input units).
    frequency_hz : float
        Frequency (Hz).
    settle_periods, measure_periods : int
        Whole periods discarded / analysed.
    t0_s : float
        Start time from the plan start (s).
    """

    index: int
    kind: str
    amplitude: float
    frequency_hz: float
    settle_periods: int
    measure_periods: int
    t0_s: float

    @property
    def duration_s(self) -> float:
        """Length of the segment (s)."""
        return (self.settle_periods + self.measure_periods) / self.frequency_hz

    @property
    def window_s(self) -> tuple[float, float]:
        """Measurement window ``[start, stop)`` from the plan start (s)."""
        return (self.t0_s + self.settle_periods / self.frequency_hz, self.t0_s + self.duration_s)


def segment_label(seg: ExcitationSegment, start_ns: int) -> str:
    """The ``header.frame_id`` of every command of ``seg`` (plan start at ``start_ns``)."""
    t0_ns = start_ns + int(round(seg.t0_s * 1e9))
    return (f"{LABEL_PREFIX}:{seg.index}:{seg.kind}:{float(seg.amplitude)!r}:"
            f"{float(seg.frequency_hz)!r}:"
            f"{seg.settle_periods}:{seg.measure_periods}:{t0_ns}")


def parse_label(label: str) -> tuple[ExcitationSegment, int] | None:
    """Inverse of :func:`segment_label`: ``(segment with t0 = 0, t0_ns)`` or None."""
    if not label.startswith(LABEL_PREFIX + ":"):
        return None
    parts = label.split(":")
    if len(parts) != 8 or parts[2] not in KINDS:
        return None
    try:
        seg = ExcitationSegment(int(parts[1]), parts[2], float(parts[3]), float(parts[4]), int(parts[5]),
                      int(parts[6]), 0.0)
        return seg, int(parts[7])
    except ValueError:
        return None


@dataclass(frozen=True)
class ExcitationPlan:
    """A stepped-sine identification plan.

    Attributes
    ----------
    fs_hz : float
        The actuator's sample rate (Hz).
    segments : tuple of ExcitationSegment
        Back to back, from ``t = 0``.
    band_hz : (float, float)
        Operational band for the design (Hz).
    preset : str or None
        Simulated preset the defaults came from.
    design : dict
        Design options (``operating_hz``, ``mode``, ``nominal_amplitude``,
        ``command_limit``) passed to :func:`design`.
    """

    fs_hz: float
    segments: tuple
    band_hz: tuple
    preset: str | None = None
    design: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.segments:
            raise ValueError("a plan needs at least one segment")
        for s in self.segments:
            if not s.frequency_hz < 0.5 * self.fs_hz:
                raise ValueError(f"segment {s.index}: frequency {s.frequency_hz!r} Hz is not below "
                                 f"Nyquist ({0.5 * self.fs_hz!r} Hz)")
        object.__setattr__(self, "_starts", [s.t0_s for s in self.segments])

    @property
    def duration_s(self) -> float:
        """Total length (s)."""
        last = self.segments[-1]
        return last.t0_s + last.duration_s

    @property
    def max_amplitude(self) -> float:
        return max(s.amplitude for s in self.segments)

    def of_kind(self, kind: str) -> list[ExcitationSegment]:
        return [s for s in self.segments if s.kind == kind]

    def segment_at(self, t_s: float) -> ExcitationSegment | None:
        """The segment running at ``t_s`` (s from the plan start), None outside."""
        if t_s < 0.0 or t_s >= self.duration_s:
            return None
        i = bisect.bisect_right(self._starts, t_s) - 1
        seg = self.segments[max(i, 0)]
        # between a plan's end and its repeats (with_repeats) nothing runs
        return seg if t_s < seg.t0_s + seg.duration_s + 1e-12 else None

    def command(self, t_s: float) -> tuple[float, int]:
        """``(command, segment index)`` at ``t_s``; ``(0.0, -1)`` outside the plan."""
        seg = self.segment_at(t_s)
        if seg is None:
            return 0.0, -1
        x = seg.frequency_hz * (t_s - seg.t0_s)
        if seg.kind == "precondition":
            return -seg.amplitude * _bump(x), seg.index
        return seg.amplitude * math.sin(2.0 * math.pi * x), seg.index

    def samples(self) -> np.ndarray:
        """Sample times ``k / fs_hz`` covering the plan (s)."""
        return np.arange(int(math.ceil(self.duration_s * self.fs_hz - 1e-9))) / self.fs_hz

    def commands(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`command` over times ``t`` (s)."""
        t = np.asarray(t, dtype=float)
        idx = np.searchsorted(self._starts, t, side="right") - 1
        idx = np.clip(idx, 0, len(self.segments) - 1)
        amp = np.array([s.amplitude for s in self.segments])[idx]
        f = np.array([s.frequency_hz for s in self.segments])[idx]
        t0 = np.array([s.t0_s for s in self.segments])[idx]
        x = f * (t - t0)
        pre = np.array([s.kind == "precondition" for s in self.segments])[idx]
        u = np.where(pre, -amp * _bump_array(x), amp * np.sin(2.0 * np.pi * x))
        ends = np.array([s.t0_s + s.duration_s for s in self.segments])[idx]
        inside = (t >= 0.0) & (t < self.duration_s) & (t < ends + 1e-12)
        return np.where(inside, u, 0.0), np.where(inside, idx, -1)

    def to_dict(self) -> dict[str, Any]:
        return {"fs_hz": self.fs_hz, "band_hz": list(self.band_hz), "preset": self.preset,
                "design": jsonable(self.design), "duration_s": self.duration_s,
                "segments": [dict(index=s.index, kind=s.kind, amplitude=s.amplitude,
                                  frequency_hz=s.frequency_hz, settle_periods=s.settle_periods,
                                  measure_periods=s.measure_periods, t0_s=s.t0_s)
                             for s in self.segments]}


def with_repeats(plan: ExcitationPlan, segments: Sequence[ExcitationSegment],
                 start_s: float) -> ExcitationPlan:
    """``plan`` with copies of ``segments`` appended from ``start_s``.

    Each copy keeps its kind, amplitude, frequency and periods and gets the
    next index.  It starts at the first instant from ``start_s`` (s from the
    plan start, at least the plan's end: where the excitation clock resumes)
    that lies a whole number of samples after its original's start, so that
    it is sampled at the same phases: near Nyquist the sampled sine, and
    with it what a hysteretic plant is driven to, depends on them (the
    piezo's 120 Hz margin run at 250 Hz read gain 0.93 instead of 1.56 one
    third of a sample off).  Between the copies nothing runs (command 0).
    The identify run re-measures a margin run this way
    (:func:`phaser_ros.core.actuator_id.margin_runs_to_remeasure`).
    """
    if start_s < plan.duration_s - 1e-9:
        raise ValueError(f"repeats start at {start_s!r} s, inside the plan (ends at "
                         f"{plan.duration_s!r} s)")
    segs = list(plan.segments)
    cursor = float(start_s)
    for s in segments:
        shift = math.ceil((cursor - s.t0_s) * plan.fs_hz - 1e-6)
        t0 = s.t0_s + shift / plan.fs_hz
        copy = ExcitationSegment(len(segs), s.kind, s.amplitude, s.frequency_hz, s.settle_periods,
                                 s.measure_periods, t0)
        segs.append(copy)
        cursor = t0 + copy.duration_s
    return ExcitationPlan(plan.fs_hz, tuple(segs), plan.band_hz, plan.preset, dict(plan.design))


def _bump(x: float) -> float:
    """Precondition shape at the fraction ``x`` of its segment: 0 -> 1 -> hold -> 0 -> rest."""
    a, b, c = _PRE_SHAPE
    if x <= 0.0 or x >= c:
        return 0.0
    if x < a:
        return 0.5 - 0.5 * math.cos(math.pi * x / a)
    if x < b:
        return 1.0
    return 0.5 + 0.5 * math.cos(math.pi * (x - b) / (c - b))


def _bump_array(x: np.ndarray) -> np.ndarray:
    a, b, c = _PRE_SHAPE
    x = np.asarray(x, dtype=float)
    up = 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, a) / a)
    down = 0.5 + 0.5 * np.cos(np.pi * np.clip(x - b, 0.0, c - b) / (c - b))
    return np.where(x <= 0.0, 0.0, np.where(x < a, up, np.where(x < b, 1.0,
                                                                  np.where(x < c, down, 0.0))))


def _chain(fs_hz: float, groups: Sequence[tuple[str, Sequence[float], Sequence[float], int, int]]
           ) -> tuple[ExcitationSegment, ...]:
    segs: list[ExcitationSegment] = []
    t0 = 0.0
    for kind, amps, freqs, settle, measure in groups:
        for a in amps:
            for f in freqs:
                seg = ExcitationSegment(len(segs), kind, float(a), float(f), int(settle), int(measure), t0)
                segs.append(seg)
                t0 += seg.duration_s
    return tuple(segs)


def _check_grid(name: str, values: Sequence[float], positive: bool = True) -> list[float]:
    out = []
    for v in values:
        x = float(v)
        if not math.isfinite(x) or (positive and x <= 0.0):
            raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        out.append(x)
    if not out:
        raise ValueError(f"{name} must not be empty")
    if any(b <= a for a, b in zip(out, out[1:])):
        raise ValueError(f"{name} must be strictly increasing, got {out!r}")
    return out


def custom_plan(fs_hz: float, amplitudes: Sequence[float], frequencies_hz: Sequence[float],
                band_hz: tuple[float, float], *, settle_periods: int = 1, measure_periods: int = 2,
                margin_amplitudes: Sequence[float] = (), margin_lf_hz: Sequence[float] = (),
                margin_hf_hz: Sequence[float] = (), margin_lf_periods: tuple[int, int] = (1, 2),
                margin_hf_periods: tuple[int, int] = (4, 4), condition_hz: float | None = None,
                precondition: tuple[float, float] | None = None, margin_min_settle_s: float = 0.0,
                preset: str | None = None, design_options: dict | None = None) -> ExcitationPlan:
    """Build a plan: conditioning, identification grid, margin runs (see the module docstring).

    Parameters
    ----------
    fs_hz : float
        Actuator rate (Hz).
    amplitudes, frequencies_hz : sequence of float
        Identification grid (peak command, input units; Hz), increasing.
    band_hz : (float, float)
        Operational band of the phaser (Hz).
    settle_periods, measure_periods : int
        Periods discarded / analysed per identification cell.
    margin_amplitudes, margin_lf_hz, margin_hf_hz : sequence of float
        Margin runs: amplitudes, and frequencies with ``margin_lf_periods`` /
        ``margin_hf_periods`` (settle, measure) each; empty for none.
    condition_hz : float, optional
        Frequency of the conditioning period; default the highest
        identification frequency.
    precondition : (float, float), optional
        ``(depth, duration_s)`` of a precondition excursion (see
        :class:`ExcitationSegment`) played before every margin-run segment, so that
        each starts from the same state as a fresh run; None for none.
    margin_min_settle_s : float
        Least settling time of a margin run (s): its settling periods are
        raised to cover it (resonance ring-down, thermal transients).
    """
    fs = float(fs_hz)
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs_hz must be finite and > 0, got {fs_hz!r}")
    amps = _check_grid("amplitudes", amplitudes)
    freqs = _check_grid("frequencies_hz", frequencies_hz)
    f1, f2 = (float(v) for v in band_hz)
    if not (0.0 < f1 < f2 < 0.5 * fs):
        raise ValueError(f"band_hz must satisfy 0 < f1 < f2 < rate/2 = {0.5 * fs!r}, "
                         f"got {band_hz!r}")
    if int(settle_periods) != settle_periods or settle_periods < 0:
        raise ValueError(f"settle_periods must be an integer >= 0, got {settle_periods!r}")
    if int(measure_periods) != measure_periods or measure_periods < 1:
        raise ValueError(f"measure_periods must be an integer >= 1, got {measure_periods!r}")
    fc = float(condition_hz) if condition_hz is not None else freqs[-1]
    groups: list = [("condition", [amps[-1]], [fc], 0, 1),
                    ("id", amps, freqs, settle_periods, measure_periods)]
    margin_lf_hz = [float(f) for f in margin_lf_hz]
    margin_hf_hz = [float(f) for f in margin_hf_hz]
    if precondition is not None:
        depth, dur = (float(v) for v in precondition)
        if not (math.isfinite(depth) and depth > 0 and math.isfinite(dur) and dur > 0):
            raise ValueError(f"precondition must be (depth > 0, duration_s > 0), "
                             f"got {precondition!r}")
    if len(margin_amplitudes):
        m_amps = _check_grid("margin_amplitudes", sorted(set(float(a) for a in margin_amplitudes)))
        for a in m_amps:
            for freqs_m, periods, name in ((margin_lf_hz, margin_lf_periods, "margin_lf_hz"),
                                           (margin_hf_hz, margin_hf_periods, "margin_hf_hz")):
                for f in (_check_grid(name, freqs_m) if freqs_m else []):
                    if precondition is not None:
                        groups.append(("precondition", [depth], [1.0 / dur], 0, 1))
                    settle = max(int(periods[0]), int(math.ceil(margin_min_settle_s * f - 1e-9)))
                    groups.append(("margin", [a], [f], settle, int(periods[1])))
    return ExcitationPlan(fs, _chain(fs, groups), (f1, f2), preset, dict(design_options or {}))


def default_plan(preset: str, quick: bool = False) -> ExcitationPlan:
    """The plan ``phaser-ros reproduce`` identifies a preset with, as one ROS run.

    Same amplitudes, frequencies and periods as
    :func:`phaser_ros.apps.reproduce.stepped_sine_preset` (identification grid at the
    preset's amplitudes, settle 1 / measure 2 periods; margin runs at the
    nominal amplitude, the largest identified one (PZT) or a third of the
    driver limit (SMA), and the driver limit), and the same design options
    as :func:`phaser_ros.apps.reproduce.design_for`.  ``quick`` uses
    :data:`QUICK`.
    """
    from .transducer import PRESETS

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    plan = QUICK if quick else FULL
    info = PRESETS[preset]
    fs = float(info.fs_hz)
    a0 = float(info.nominal_amplitude)
    cmd = float(info.command_limit)
    f1, f2 = (float(v) for v in info.band_hz)
    tests = tuple(float(f) for f in info.test_frequencies_hz)
    if preset == "sma":
        return custom_plan(fs, info.amplitudes, plan.sma_id_hz, (f1, f2),
                           margin_amplitudes=[a0, cmd / 3.0, cmd],
                           margin_lf_hz=np.geomspace(f1, f2, plan.sma_lf_points),
                           margin_hf_hz=np.geomspace(2.0 * f2, 0.475 * fs, plan.sma_hf_points),
                           margin_lf_periods=(1, 2), margin_hf_periods=(4, 4),
                           precondition=(1.5 * a0, 2.0), preset=preset,
                           design_options=dict(operating_hz=(min(tests), max(tests))))
    amps_all = tuple(float(a) for a in info.amplitudes)
    amps = amps_all if plan.piezo_amplitudes is None else tuple(
        amps_all[i] for i in plan.piezo_amplitudes)
    res_hz = float(info.resonance_hz or 0.3 * fs)
    hf = np.union1d(np.geomspace(2.0 * f2, 0.49 * fs, plan.piezo_hf_points),
                    np.linspace(0.75 * res_hz, 1.3 * res_hz, 23))
    f_lo, f_hi = (float(v) for v in plan.fig18_hz)
    op = (min(f_lo, min(tests)), max(f_hi, max(tests)))
    return custom_plan(fs, amps, plan.piezo_id_hz, (f1, f2),
                       margin_amplitudes=[a0, amps[-1], cmd],
                       margin_lf_hz=np.geomspace(f1, f2, plan.piezo_lf_points),
                       margin_hf_hz=hf[hf > f2 * 1.01], margin_lf_periods=(1, 2),
                       margin_hf_periods=(20, 5), preset=preset,
                       design_options=dict(operating_hz=op, mode=None))


def round_rate(fs: float) -> float:
    """A measured rate rounded to a plausible nominal one (3 significant digits).

    Raises
    ------
    ValueError
        If ``fs`` is not a positive finite rate (Hz).
    """
    if not math.isfinite(fs) or fs <= 0:
        raise ValueError(f"cannot infer the sample rate from the stamps ({fs!r} Hz)")
    mag = 10 ** (math.floor(math.log10(fs)) - 2)
    return float(round(fs / mag) * mag)
