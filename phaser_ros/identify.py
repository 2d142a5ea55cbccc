"""``phaser-ros identify``: from a new actuator to a ready controller parameter file.

Excites the actuator over ROS 2 with stepped sines, measures its
first-harmonic gain and phase per amplitude and frequency, finds the flat
quasistatic band and the lag ``phi(A)``, runs the paper's design procedure
(:func:`~phaser_ros.core.design.design_controller`) and writes a
``--params-file`` YAML for the controller node, plus the identification
data (JSON, with a Preisach model fitted to the same data for
``phaser-ros compare``), Bode and ``phi(A)`` plots.  It refuses to write a
design when the data are inconsistent (no flat band, ``phi(A)`` not
monotonic, too noisy, too many lost samples) and says why.

Sources of data
---------------
* **ROS** (default): publishes ``msg_defs/StampedScalar`` on
  ``--command-topic`` and subscribes ``--displacement-topic`` (and, if some
  node publishes it, ``--applied-topic``) with the nodes' control QoS
  (:data:`phaser_ros.ros.qos.CONTROL_QOS`: best effort, volatile; the
  readers keep a deeper queue so that a busy moment does not lose samples).
  A receive thread takes the samples itself (:mod:`phaser_ros.ros.direct`,
  no executor) and replies to each at once.
* ``--from-bag BAG``: the same analysis on a rosbag2 bag of those topics
  (recorded with ``--save-bag`` or ``phaser-ros record`` during an identify
  run: every command message carries its plan segment in
  ``header.frame_id``).
* ``--offline PRESET``: the same plan run in-process on the simulated
  transducer (no ROS) -- the reference the ROS run is compared with.

Excitation and timing
---------------------
The plan is a chain of segments ``A sin(2 pi f (t - t0))``, each starting and
ending at zero after whole periods: one *conditioning* period at the largest
identification amplitude, then the identification grid (amplitudes
increasing, frequencies increasing within each), then the *margin runs*
(the nominal amplitude up to the driver's limit, from the band's lower edge
to near Nyquist) the design needs for its stability margins.  The
conditioning cycle puts every relay inside the identified range in the same
state as a freshly reset simulated SMA (negative saturation, then rest), and
with increasing amplitudes each segment then sees the state a fresh run
would see after its first period, so the result equals the offline
per-run stepped sine (:func:`phaser_ros.core.identification.stepped_sine`,
``phaser-ros reproduce``).  Settling periods are discarded; the measurement
window spans whole periods.

The *actuator's* timing defines the samples.  The excitation has its own
clock: sample ``n`` of the plan is ``u(n / rate)``.  When a displacement
sample arrives fresh (early enough for a reply to reach the actuator before
its next cycle: within a period minus twice the transport latency floor of
its stamp), the identify node publishes the next excitation sample, stamped
with its excitation time; a stale sample (this process running behind) gets
no reply, and an actuator stall simply pauses the excitation.  Either way
the actuator *holds* its command for a cycle rather than receiving the
excitation late or skipping part of it -- for a rate-independent hysteresis
a hold changes nothing, while a skipped sample near a reversal would change
the memory.  The lock-in is a least-squares fit of ``1, cos, sin`` (plus
harmonics for the noise estimate) over the (command actually applied,
displacement) pairs against the excitation time of the applied command,
for the command and the displacement alike, so lost samples are irregular
sampling, not a phase error.

Pairing
-------
* If the actuator publishes the command it applied at each cycle on
  ``--applied-topic`` (``command_applied``, stamp equal to the
  displacement's; the simulated actuator node does), pairs are exact: the
  echoed value is the latest published command with that value before the
  stamp.
* Otherwise the applied command is inferred by time: the latest command
  whose publication time plus the transport latency (median of receive
  time minus stamp over the displacement samples received without backlog)
  precedes the displacement's stamp.  Pairs within one latency spread of a
  cycle boundary are counted as *uncertain* and refused above
  ``--max-uncertain-percent``; a wrong pairing is an error of one excitation
  sample, ``360 f / rate`` degrees (0.036 deg at 0.1 Hz and 1 kHz, 18 deg at
  50 Hz), i.e. a lag growing with the frequency.

A sample at which the actuator held the previous command (same excitation
time) is dropped and counted (``holds``).  Each measurement window expects
``duration * rate`` excitation samples; those never applied (lost
displacement or echo messages, a command overwritten by the next one) are
counted per window, and more than ``--max-drop-percent`` (default 5 %)
missing in any window refuses the design. Windows shorter than
:data:`MIN_DROP_WINDOW` samples (the margin runs near Nyquist: 10-40
samples, where one late command is 3-10 %) are judged together per run
(kind and amplitude): one hold there is not 5 % of anything the design uses.
(Measured on the piezo over ROS at 1 kHz: 0.6 % of the commands held,
spread over the run; with every window judged alone a 24-sample window at
205 Hz with 2 holds refused a design that equals the offline one to
1e-4 in gain and 0.004 deg in the phaser table.)

Safety
------
* Every amplitude of the plan must lie within ``--max-amplitude`` (default
  the preset's driver limit; required for an unknown actuator).
* ``--max-displacement D``: abort as soon as ``|y - y_rest| > D``
  (``y_rest`` measured before the run); a non-finite displacement always
  aborts.  A stalled displacement stream (nothing for ``--stall-timeout-s``)
  aborts.
* On abort, at the end of the plan, on Ctrl-C (SIGINT) or SIGTERM, the
  command is ramped linearly to rest (``--rest-command``, default 0) over
  ``--ramp-s`` and then held there; a second Ctrl-C sends the rest command at
  once.  The rest command is also published directly (without waiting for
  the displacement) several times before the node exits.

Run ``phaser-ros identify --help``; the README describes the workflow.
"""

from __future__ import annotations

import argparse
import bisect
import gc
import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = [
    "Segment",
    "Plan",
    "Record",
    "SegmentResult",
    "Identification",
    "IdentificationError",
    "default_plan",
    "custom_plan",
    "simulate_plan",
    "lockin",
    "analyse",
    "check",
    "fit_model",
    "design",
    "offline_identification",
    "segment_label",
    "parse_label",
    "main",
]

LABEL_PREFIX = "phaser_ros.identify"
KINDS = ("condition", "id", "margin", "precondition")

#: shape of a precondition segment (fractions of its duration): ramp down, hold, ramp up, rest
_PRE_SHAPE = (0.125, 0.5, 0.625)


class IdentificationError(RuntimeError):
    """The data do not support a design (the message says why)."""


# ---------------------------------------------------------------------------
# plan
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Segment:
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


def segment_label(seg: Segment, start_ns: int) -> str:
    """The ``header.frame_id`` of every command of ``seg`` (plan start at ``start_ns``)."""
    t0_ns = start_ns + int(round(seg.t0_s * 1e9))
    return (f"{LABEL_PREFIX}:{seg.index}:{seg.kind}:{float(seg.amplitude)!r}:"
            f"{float(seg.frequency_hz)!r}:"
            f"{seg.settle_periods}:{seg.measure_periods}:{t0_ns}")


def parse_label(label: str) -> tuple[Segment, int] | None:
    """Inverse of :func:`segment_label`: ``(segment with t0 = 0, t0_ns)`` or None."""
    if not label.startswith(LABEL_PREFIX + ":"):
        return None
    parts = label.split(":")
    if len(parts) != 8 or parts[2] not in KINDS:
        return None
    try:
        seg = Segment(int(parts[1]), parts[2], float(parts[3]), float(parts[4]), int(parts[5]),
                      int(parts[6]), 0.0)
        return seg, int(parts[7])
    except ValueError:
        return None


@dataclass(frozen=True)
class Plan:
    """A stepped-sine identification plan.

    Attributes
    ----------
    fs_hz : float
        The actuator's sample rate (Hz).
    segments : tuple of Segment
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

    def of_kind(self, kind: str) -> list[Segment]:
        return [s for s in self.segments if s.kind == kind]

    def segment_at(self, t_s: float) -> Segment | None:
        """The segment running at ``t_s`` (s from the plan start), None outside."""
        if t_s < 0.0 or t_s >= self.duration_s:
            return None
        i = bisect.bisect_right(self._starts, t_s) - 1
        return self.segments[max(i, 0)]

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
        inside = (t >= 0.0) & (t < self.duration_s)
        return np.where(inside, u, 0.0), np.where(inside, idx, -1)

    def to_dict(self) -> dict[str, Any]:
        return {"fs_hz": self.fs_hz, "band_hz": list(self.band_hz), "preset": self.preset,
                "design": _jsonable(self.design), "duration_s": self.duration_s,
                "segments": [dict(index=s.index, kind=s.kind, amplitude=s.amplitude,
                                  frequency_hz=s.frequency_hz, settle_periods=s.settle_periods,
                                  measure_periods=s.measure_periods, t0_s=s.t0_s)
                             for s in self.segments]}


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
           ) -> tuple[Segment, ...]:
    segs: list[Segment] = []
    t0 = 0.0
    for kind, amps, freqs, settle, measure in groups:
        for a in amps:
            for f in freqs:
                seg = Segment(len(segs), kind, float(a), float(f), int(settle), int(measure), t0)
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
                preset: str | None = None, design_options: dict | None = None) -> Plan:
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
        :class:`Segment`) played before every margin-run segment, so that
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
    return Plan(fs, _chain(fs, groups), (f1, f2), preset, dict(design_options or {}))


def default_plan(preset: str, quick: bool = False) -> Plan:
    """The plan ``phaser-ros reproduce`` identifies a preset with, as one ROS run.

    Same amplitudes, frequencies and periods as
    :func:`phaser_ros.reproduce.identify` (identification grid at the
    preset's amplitudes, settle 1 / measure 2 periods; margin runs at the
    nominal amplitude, the largest identified one (PZT) or a third of the
    driver limit (SMA), and the driver limit), and the same design options
    as :func:`phaser_ros.reproduce.design_for`.  ``quick`` uses
    ``reproduce.QUICK``.
    """
    from . import reproduce
    from .core.transducer import PRESETS

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    plan = reproduce.QUICK if quick else reproduce.FULL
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
    """

    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    fs_hz: float
    source: str = "offline"
    stats: dict = field(default_factory=dict)
    held_t: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class SegmentResult:
    """Lock-in of one measurement window.

    ``gain`` and ``phase_deg`` of ``Y1/U1`` (negative = lag); ``phase_std_deg``
    the standard deviation of the phase from the fit residual (noise beyond
    the first 10 harmonics); ``expected``/``received`` samples in the window
    and ``drop_fraction``.
    """

    segment: Segment
    gain: float
    phase_deg: float
    phase_std_deg: float
    expected: int
    received: int
    y_min: float
    y_max: float
    held: int = 0

    @property
    def drop_fraction(self) -> float:
        """Missing or held samples over expected ones (one sample of edge rounding is no loss).

        A hold (the actuator applying the previous command again because the
        next one came late) is counted with the losses: it is harmless for a
        rate-independent hysteresis but distorts what the plant's own dynamics
        see (a resonance rings, the phase shifts by tenths of a degree at 10 %
        holds on the piezo at 10 Hz).
        """
        if not self.expected:
            return 1.0
        return (max(0, self.expected - self.received - 1) + self.held) / self.expected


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


def _segment_result(seg: Segment, t: np.ndarray, u: np.ndarray, y: np.ndarray,
                    fs: float, held_t: np.ndarray | None = None) -> SegmentResult | None:
    a, b = seg.window_s
    i0, i1 = np.searchsorted(t, [a - 1e-9, b - 1e-9])
    expected = int(round((b - a) * fs))
    n = i1 - i0
    held = 0
    if held_t is not None and held_t.size:
        h0, h1 = np.searchsorted(held_t, [a - 1e-9, b - 1e-9])
        held = int(h1 - h0)
    if n < 8:
        return SegmentResult(seg, math.nan, math.nan, math.inf, expected, int(n), math.nan,
                             math.nan, held)
    ts, us, ys = t[i0:i1], u[i0:i1], y[i0:i1]
    f = seg.frequency_hz
    U, _ = lockin(ts, us, f)
    n_h = max(1, min(10, int(0.5 * fs / f) - 1, (n - 2) // 2 - 1))
    Y, ry = lockin(ts, ys, f, harmonics=n_h)
    if abs(U) == 0.0:
        return SegmentResult(seg, math.nan, math.nan, math.inf, expected, int(n), math.nan,
                             math.nan, held)
    r = Y / U
    phase = math.degrees(math.atan2(r.imag, r.real))
    std = math.degrees(ry / (abs(Y) * math.sqrt(n / 2.0))) if abs(Y) > 0 else math.inf
    return SegmentResult(seg, abs(r), phase, std, expected, int(n), float(ys.min()),
                         float(ys.max()), held)


@dataclass
class Identification:
    """Everything measured: per-segment results and the responses for the design.

    Attributes
    ----------
    plan : Plan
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

    plan: Plan
    record: Record
    results: list
    response: Any
    loop_response: Any
    phase_std_deg: np.ndarray

    def lags(self, band_hz: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """``(amplitudes, lag_deg)``: minus the mean phase over the frequencies in ``band_hz``."""
        from .core.identification import phase_table

        tab = phase_table(self.response, band_hz)
        return np.asarray(tab.amplitudes), np.asarray(tab.lag_deg)


def _grid_response(results: list, fs: float):
    from .core.identification import FrequencyResponse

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


def analyse(record: Record, plan: Plan) -> Identification:
    """Lock-in of every identification and margin segment of a record.

    Raises
    ------
    IdentificationError
        If a segment of the identification grid has no data at all.
    """
    t, u, y, fs = record.t, record.u, record.y, record.fs_hz
    order = np.argsort(t, kind="stable")
    t, u, y = t[order], u[order], y[order]
    held_t = np.sort(np.asarray(record.held_t, dtype=float))
    results = []
    for seg in plan.segments:
        if seg.kind in ("condition", "precondition"):
            continue
        results.append(_segment_result(seg, t, u, y, fs, held_t))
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
    margins = [r for r in results if r.segment.kind == "margin" and math.isfinite(r.phase_deg)]
    loop = None
    if margins:
        loop, _ = _grid_response(margins, fs)
        if np.any(np.isnan(loop.gain)):
            loop = None  # incomplete grid (a run was lost): the design uses the identification only
    return Identification(plan, record, results, resp, loop, std)


def simulate_plan(plant: Any, plan: Plan) -> Record:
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
          min_margin_fraction: float | None = 0.3) -> dict[str, Any]:
    """Consistency checks of an identification; ``{'ok': bool, 'problems': [...], ...}``.

    * **drops**: in every analysed window at most ``max_drop_percent`` of the
      expected samples missing (windows under :data:`MIN_DROP_WINDOW` samples
      pooled per run);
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
            "lost; rerun on a quieter machine (or with --rt-priority), or lower the rate")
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
    from .core.inverse import fit_preisach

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
#: ``phaser-ros bench loop`` (1113 us, loop input mode, README "Loop timing"),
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
    from .core.design import design_controller
    from .core.transducer import PRESETS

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


def offline_identification(preset: str, plan: Plan | None = None, noise_std: float | None = None,
                           seed: int | None = 0) -> Identification:
    """The plan run offline on a simulated preset, analysed (the ROS run's reference)."""
    from .core.transducer import make_transducer

    plan = plan if plan is not None else default_plan(preset)
    plant = make_transducer(preset, fs_hz=plan.fs_hz, noise_std=noise_std, seed=seed)
    return analyse(simulate_plan(plant, plan), plan)


# ---------------------------------------------------------------------------
# ROS run
# ---------------------------------------------------------------------------
class _Progress:
    """A progress bar with the time left, on stderr (in place on a terminal)."""

    def __init__(self, total_s: float, stream=None, width: int = 30) -> None:
        self.total = max(total_s, 1e-9)
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self._last_line = ""
        self._last_seg = None
        self._t_wall0 = time.monotonic()

    def update(self, t_s: float, seg: Segment | None, extra: str = "") -> None:
        frac = min(max(t_s / self.total, 0.0), 1.0)
        n = int(round(frac * self.width))
        wall = time.monotonic() - self._t_wall0
        # the excitation advances slower than the wall clock when the actuator holds
        pace = wall / t_s if t_s > 1.0 else 1.0
        left = max(self.total - t_s, 0.0) * max(pace, 1.0)
        what = (f"{seg.kind} A={seg.amplitude:g} f={seg.frequency_hz:g} Hz" if seg is not None
                else "rest")
        line = (f"[{'#' * n}{'-' * (self.width - n)}] {100 * frac:5.1f} %  {what:<34s} "
                f"elapsed {_hms(time.monotonic() - self._t_wall0)}  left ~{_hms(left)}{extra}")
        if self.tty:
            self.stream.write("\r" + line[:150].ljust(len(self._last_line)))
            self.stream.flush()
        elif seg is not None and (self._last_seg is None or seg.index != self._last_seg):
            self.stream.write(line + "\n")
            self.stream.flush()
        self._last_line = line[:150]
        self._last_seg = None if seg is None else seg.index

    def close(self) -> None:
        if self.tty and self._last_line:
            self.stream.write("\n")
            self.stream.flush()


def _hms(s: float) -> str:
    s = int(round(s))
    if s >= 3600:
        return f"{s // 3600:d}:{(s % 3600) // 60:02d}:{s % 60:02d}"
    return f"{s // 60:d}:{s % 60:02d}"


class RosIdentifier:
    """Runs a plan on an actuator over ROS 2 (see the module docstring).

    Parameters
    ----------
    plan : Plan
        What to play; its ``fs_hz`` is the actuator's rate.
    command_topic, displacement_topic, applied_topic : str
        Topics; ``applied_topic`` is used if something publishes it.
    max_displacement : float or None
        Abort limit on ``|y - y_rest|`` (output units).
    rest_command : float
        Command at rest (input units).
    ramp_s : float
        Ramp to rest (s).
    stall_timeout_s : float
        Abort when no displacement arrives for this long (s).
    discovery_timeout_s : float
        Wait this long for the actuator (s).
    save_bag : str or None
        Write what was published and received to this rosbag2 directory.
    progress : bool
        Show the progress bar.
    """

    def __init__(self, plan: Plan, command_topic: str = "command",
                 displacement_topic: str = "displacement", applied_topic: str = "command_applied",
                 max_displacement: float | None = None, rest_command: float = 0.0,
                 ramp_s: float = 0.5, stall_timeout_s: float = 1.0,
                 discovery_timeout_s: float = 20.0, save_bag: str | None = None,
                 progress: bool = True, rest_probe_s: float = 0.5, node_name: str = "identify",
                 log=None) -> None:
        self.plan = plan
        self.topics = (command_topic, displacement_topic, applied_topic)
        if max_displacement is not None and not (math.isfinite(max_displacement)
                                                 and max_displacement > 0):
            raise ValueError(f"max_displacement must be finite and > 0, got {max_displacement!r}")
        self.max_displacement = max_displacement
        self.rest_command = float(rest_command)
        self.ramp_s = float(ramp_s)
        self.stall_timeout_s = float(stall_timeout_s)
        self.discovery_timeout_s = float(discovery_timeout_s)
        self.save_bag = save_bag
        self.show_progress = progress
        self.rest_probe_s = float(rest_probe_s)
        self.node_name = node_name
        self.log = log if log is not None else (lambda text: print(text, file=sys.stderr))
        self.period_ns = int(round(1e9 / plan.fs_hz))
        # logs (appended by the receive thread only)
        self.disp: list[tuple[int, int, float]] = []  # (stamp, receive, value)
        self.applied: list[tuple[int, float, int]] = []  # (stamp, value, receive)
        self.sent: list[tuple[int, int, float, int]] = []  # (publish, target stamp, value, seg)
        self.state = "waiting"
        self.abort_reason: str | None = None
        self.start_ns: int | None = None
        self.y_rest = math.nan
        self.frame_id = ""
        self._last_rx = time.monotonic()
        self._ramp_from = 0.0
        self._ramp_t0: int | None = None
        self._last_u = self.rest_command
        self.stale = 0
        self.keep_alive_sent = 0
        self._pub_lock = threading.Lock()
        self._last_pub = None
        self._lat_floor = 10**9
        self._n = 0
        fs = float(plan.fs_hz)
        self._fs_int = int(fs) if fs == int(fs) and 1_000_000_000 % int(fs) == 0 else 0
        self._stop = threading.Event()

    # -------------------------------------------------------------- callbacks
    def _publish(self, value: float, target_ns: int, seg: int, label: str) -> None:
        with self._pub_lock:
            msg = self._msg
            msg.value = float(value)
            msg.header.stamp.sec = target_ns // 1_000_000_000
            msg.header.stamp.nanosec = target_ns % 1_000_000_000
            msg.header.frame_id = label
            t_pub = time.time_ns()
            self.pub.publish(msg)
            self._last_u = value
            self._last_pub = (value, target_ns, seg, label, time.monotonic())
            self.sent.append((t_pub, target_ns, float(value), seg))

    def _keep_alive(self) -> None:
        """Re-send the last command while the actuator sends no samples (its loop stalled).

        The reactive excitation publishes only in reply to samples; an
        actuator whose loop stalls longer than its command timeout would then
        apply its safe command when it resumes -- a jump that rewrites the
        hysteresis memory.  Re-sending the same command (same excitation
        time) keeps it fresh: to the plant that is a hold.
        """
        period = max(0.02, 4.0 / self.plan.fs_hz)
        while not self._stop.wait(period):
            last = self._last_pub
            if last is None or self.state not in ("probing", "running", "ramping"):
                continue
            if time.monotonic() - last[4] >= period:
                self._publish(last[0], last[1], last[2], last[3])
                self.keep_alive_sent += 1

    def _on_applied(self, msg) -> None:
        st = msg.header.stamp
        self.applied.append((st.sec * 1_000_000_000 + st.nanosec, msg.value, time.time_ns()))

    def abort(self, reason: str) -> None:
        """Stop the plan: ramp to rest (callable from any thread)."""
        if self.abort_reason is None and self.state not in ("done",):
            self.abort_reason = reason
        if self.state in ("waiting", "probing"):
            self.state = "done"
        elif self.state == "running":
            self._begin_ramp()

    def _begin_ramp(self) -> None:
        self._ramp_from = self._last_u
        self._ramp_t0 = None
        self.state = "ramping"

    def _on_disp(self, msg) -> None:
        st = msg.header.stamp
        t_k = st.sec * 1_000_000_000 + st.nanosec
        rx = time.time_ns()
        y = msg.value
        self.disp.append((t_k, rx, y))
        self._last_rx = time.monotonic()
        if not self.frame_id:
            self.frame_id = msg.header.frame_id
        state = self.state
        if state == "waiting":
            return
        if not math.isfinite(y):
            self.abort(f"non-finite displacement {y!r}")
            state = self.state
        elif (self.max_displacement is not None and math.isfinite(self.y_rest)
              and abs(y - self.y_rest) > self.max_displacement):
            self.abort(f"displacement {y:.6g} is {abs(y - self.y_rest):.6g} from rest "
                       f"({self.y_rest:.6g}), beyond --max-displacement {self.max_displacement:g}")
            state = self.state
        # reply only to a fresh sample, early enough for the reply to reach the actuator
        # before its next cycle (twice the transport-latency floor plus 50 us of margin);
        # otherwise the actuator holds its command one more cycle -- a hold, detected and
        # harmless -- rather than receiving a late command it might apply a cycle late
        lat = rx - t_k
        if 0 <= lat < self._lat_floor:
            self._lat_floor = lat
        if lat >= self.period_ns - 2 * self._lat_floor - 50_000 and state != "ramping":
            self.stale += 1
            return
        target = t_k + self.period_ns
        if state == "probing":
            self._publish(self.rest_command, target, -1, f"{LABEL_PREFIX}:rest")
            if t_k - self._probe_t0 >= self.rest_probe_s * 1e9 and len(self.disp) > 10:
                ys = [v for (_, _, v) in self.disp[self._probe_i0:]]
                self.y_rest = float(np.median(ys)) if ys else math.nan
                self._labels = {sg.index: segment_label(sg, target) for sg in self.plan.segments}
                self._n = 0
                self.start_ns = target
                self.state = "running"
            return
        if state == "running":
            # the excitation's own clock: sample n of the plan, one per reply, so that a
            # late reply or an actuator stall holds the excitation instead of skipping it
            tau_ns = (self._n * 1_000_000_000) // self._fs_int if self._fs_int else int(
                round(self._n * 1e9 / self.plan.fs_hz))
            tau = tau_ns * 1e-9
            if tau >= self.plan.duration_s:
                self._begin_ramp()
                state = "ramping"
            else:
                u, si = self.plan.command(tau)
                self._publish(self.rest_command + u, self.start_ns + tau_ns, si, self._labels[si])
                self._n += 1
                return
        if state == "ramping":
            if self._ramp_t0 is None:
                self._ramp_t0 = target
            dt = (target - self._ramp_t0) * 1e-9
            if dt < self.ramp_s:
                w = dt / self.ramp_s if self.ramp_s > 0 else 1.0
                u = self._ramp_from + (self.rest_command - self._ramp_from) * w
            else:
                u = self.rest_command
                if dt >= self.ramp_s + 0.2:
                    self.state = "done"
            self._publish(u, target, -1, f"{LABEL_PREFIX}:rest")

    # -------------------------------------------------------------------- run
    def run(self) -> Record:
        """Play the plan; return the paired record (also after an abort).

        Raises
        ------
        IdentificationError
            No actuator found, or the run was aborted (``abort_reason``), after
            the actuator was returned to rest.
        """
        import rclpy
        from rclpy.context import Context
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions

        from msg_defs.msg import StampedScalar
        from .ros.direct import DirectSubscription
        from .ros.qos import CONTROL_QOS

        ctx = Context()
        rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node(self.node_name, context=ctx)
        self._msg = StampedScalar()
        self.pub = node.create_publisher(StampedScalar, self.topics[0], CONTROL_QOS)
        # same reliability/durability as CONTROL_QOS (matches the actuator's best-effort
        # publisher); a deeper queue so that a busy moment does not drop samples
        sub_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                             reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
        # taken by a receive thread that sleeps in rcl_wait (GIL released) and replies the
        # moment a sample is there: an executor adds ~140 us of CPU per message and its
        # scheduling jitter, and every reply later than the actuator's next tick is a hold
        self._disp_sub = DirectSubscription(node, StampedScalar, self.topics[1], sub_qos)
        self._applied_sub = DirectSubscription(node, StampedScalar, self.topics[2], sub_qos)
        spinner = threading.Thread(target=self._receive, args=(ctx,), daemon=True,
                                   name="identify-receive")
        spinner.start()
        keeper = threading.Thread(target=self._keep_alive, daemon=True, name="identify-keep-alive")
        keeper.start()
        progress = _Progress(self.plan.duration_s) if self.show_progress else None
        interrupted = 0
        # the reply to each sample must leave within a fraction of a period: a full
        # collection over the growing sample logs (10^5..10^6 tuples) stalls all threads for
        # milliseconds, i.e. held commands. The run creates no reference cycles: collect
        # once, freeze what exists, and collect again after the run.
        gc_was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            self._wait_for_actuator(node)
            self._probe_i0 = len(self.disp)
            self._probe_t0 = self.disp[-1][0]
            self.state = "probing"
            while self.state != "done":
                try:
                    self._watch(progress)
                except KeyboardInterrupt:
                    interrupted += 1
                    if interrupted == 1:
                        self.log("\ninterrupted: returning the actuator to rest (Ctrl-C again to "
                                 "send the rest command at once)")
                        self.abort("interrupted (SIGINT)")
                    else:
                        break
        finally:
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            if progress is not None:
                progress.close()
            self.state = "done"  # no more replies or keep-alive re-sends: rest only
            self._rest_now()
            self._stop.set()
            spinner.join(2.0)
            keeper.join(2.0)
            if not spinner.is_alive():
                self._drain()  # the echoes of the last samples
                self._disp_sub.destroy()
                self._applied_sub.destroy()
            node.destroy_node()
            rclpy.try_shutdown(context=ctx)
            if self.save_bag:
                self._write_bag()
        if interrupted and self.abort_reason is None:
            self.abort_reason = "interrupted (SIGINT)"
        record = self.record()
        if self.abort_reason:
            raise IdentificationError(f"identification aborted: {self.abort_reason}; the actuator "
                                      f"was returned to rest ({self.rest_command:g})")
        return record

    def _receive(self, ctx) -> None:
        """Receive thread: wait for displacement samples, reply to each, log the echoes."""
        while not self._stop.is_set() and ctx.ok():
            try:
                self._disp_sub.wait(0.05)
                self._drain()
            except Exception as exc:  # noqa: BLE001 - stop the run, report it
                self.abort(f"receive error: {exc!r}")
                if self.state != "ramping":
                    self.state = "done"
                time.sleep(0.01)

    def _drain(self) -> None:
        """Handle every displacement sample and applied-command echo waiting."""
        self._disp_sub.drain(self._on_disp, limit=10**6)
        self._applied_sub.drain(self._on_applied, limit=10**6)

    def _wait_for_actuator(self, node) -> None:
        end = time.monotonic() + self.discovery_timeout_s
        while time.monotonic() < end:
            if self.pub.get_subscription_count() > 0 and len(self.disp) >= 20:
                self._check_rate()
                return
            time.sleep(0.05)
        raise IdentificationError(
            f"no actuator: after {self.discovery_timeout_s:g} s, {len(self.disp)} samples on "
            f"{self.topics[1]!r} and {self.pub.get_subscription_count()} subscriber(s) of "
            f"{self.topics[0]!r} (is the actuator running on this ROS_DOMAIN_ID?)")

    def _check_rate(self) -> None:
        """The actuator's sample period (median of recent stamps) must match the plan's rate."""
        st = np.array([d[0] for d in self.disp[-20:]], dtype=float)
        per = float(np.median(np.diff(st))) * 1e-9
        if per > 0 and abs(per * self.plan.fs_hz - 1.0) > 0.2:
            raise IdentificationError(
                f"the actuator samples every {per * 1e3:.3g} ms ({1 / per:.4g} Hz), the plan "
                f"expects {self.plan.fs_hz:g} Hz: pass --rate-hz")

    def _watch(self, progress) -> None:
        time.sleep(0.1)
        if self.state in ("running", "ramping", "probing") and (
                time.monotonic() - self._last_rx > self.stall_timeout_s):
            self.abort(f"no displacement for {self.stall_timeout_s:g} s (stalled stream)")
            self.state = "done"
        if progress is not None and self.start_ns is not None:
            tau = self._n / self.plan.fs_hz
            progress.update(tau, self.plan.segment_at(tau))

    def _rest_now(self) -> None:
        """Publish the rest command directly, a few times (best effort)."""
        try:
            for _ in range(10):
                self._publish(self.rest_command, time.time_ns(), -1, f"{LABEL_PREFIX}:rest")
                time.sleep(0.01)
        except Exception as exc:  # noqa: BLE001 - shutting down anyway
            self.log(f"could not publish the rest command: {exc!r}")

    def _write_bag(self) -> None:
        """Write the run as a rosbag2 bag: what was published and received, as StampedScalar.

        Rebuilt from the logs after the run (serialising 1000 messages a
        second inside the callbacks would slow them down): the commands with
        their target stamps and segment labels, timed by their publication;
        displacement and applied-command echo with their stamps, timed by
        their reception; the displacement's frame_id as received.
        """
        from rclpy.serialization import serialize_message
        from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                        QosReliability, QosTime)

        from msg_defs.msg import StampedScalar
        from .bag.io import BagWriter

        inf = QosTime(9223372036, 854775807)
        qos = Qos(QosHistory.KEEP_LAST, 1, QosReliability.BEST_EFFORT, QosDurability.VOLATILE,
                  inf, inf, QosLiveliness.AUTOMATIC, inf, False)
        labels = getattr(self, "_labels", {})
        rows: list[tuple[int, int, bytes]] = []
        msg = StampedScalar()

        def ser(stamp: int, value: float, frame: str) -> bytes:
            msg.header.stamp.sec = stamp // 1_000_000_000
            msg.header.stamp.nanosec = stamp % 1_000_000_000
            msg.header.frame_id = frame
            msg.value = float(value)
            return serialize_message(msg)

        for t_pub, target, value, seg in self.sent:
            rows.append((t_pub, 0, ser(target, value, labels.get(seg, f"{LABEL_PREFIX}:rest"))))
        for stamp, rx, value in self.disp:
            rows.append((rx, 1, ser(stamp, value, self.frame_id)))
        for stamp, value, rx in self.applied:
            rows.append((rx, 2, ser(stamp, value, self.frame_id)))
        rows.sort(key=lambda r: r[0])
        with BagWriter(self.save_bag) as bag:
            used = {k for _, k, _ in rows}
            for k, name in enumerate(self.topics):
                if k in used:
                    bag.add_topic(_absolute(name), "msg_defs/msg/StampedScalar", [qos])
            for ts, k, data in rows:
                bag.write(_absolute(self.topics[k]), ts, data)
        self.log(f"wrote {self.save_bag}")

    # ------------------------------------------------------------- pairing
    def record(self) -> Record:
        """Pair the logs into a :class:`Record` (see "Pairing" in the module docstring)."""
        rec = pair_samples(self.disp, self.applied, self.sent, self.start_ns, self.plan.fs_hz,
                           "ros")
        rec.stats["stale_replies_skipped"] = self.stale
        rec.stats["keep_alive_resent"] = self.keep_alive_sent
        return rec


def _absolute(topic: str) -> str:
    return topic if topic.startswith("/") else "/" + topic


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
        Plan start.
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
            if not idx:
                continue
            k = _bisect_indexed(pub_l, idx, st)
            if k >= 0:
                which[j] = idx[k]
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
    ok = (which >= 0) & np.isfinite(dv)
    ok &= np.where(which >= 0, s_seg[np.clip(which, 0, None)] >= 0, False)
    w = which[ok]
    tau_ns = s_st[w] - int(start_ns)
    y = dv[ok]
    first = np.concatenate([[True], np.diff(tau_ns) != 0])
    stats["holds"] = int(np.sum(~first))
    stats["paired"] = int(np.sum(first))
    stats["stale_replies_skipped"] = stats.get("stale_replies_skipped", 0)
    return Record(tau_ns[first] * 1e-9, s_val[w][first], y[first], fs_hz, source, stats,
                  tau_ns[~first] * 1e-9)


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


def read_bag(path: str, command_topic: str = "command", displacement_topic: str = "displacement",
             applied_topic: str = "command_applied") -> tuple[Plan | None, Record, str, list]:
    """Read an identify run from a rosbag2 bag.

    Returns ``(segments plan or None, record, displacement frame_id, notes)``;
    the plan is rebuilt from the command labels (``fs_hz`` from the
    displacement stamps), with the segments' ``t0`` from the labels.
    """
    from .bag.io import BagError, open_bag

    notes: list[str] = []
    names = {_absolute(command_topic): "cmd", _absolute(displacement_topic): "disp",
             _absolute(applied_topic): "app"}
    with open_bag(path) as bag:
        have = {n for n in names if n in bag.topics}
        if _absolute(displacement_topic) not in have:
            raise BagError(f"{path}: no {_absolute(displacement_topic)} in the bag (topics: "
                           f"{', '.join(sorted(bag.topics))})")
        if _absolute(command_topic) not in have:
            raise BagError(f"{path}: no {_absolute(command_topic)} in the bag (topics: "
                           f"{', '.join(sorted(bag.topics))})")
        dec = {n: bag.decoder(n) for n in have}
        disp, applied, sent = [], [], []
        segs: dict[int, tuple[Segment, int]] = {}
        frame = ""
        for topic, ts, raw in bag.messages(sorted(have)):
            msg = dec[topic](raw)
            st = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            kind = names[topic]
            if kind == "disp":
                disp.append((st, ts, float(msg.data if hasattr(msg, "data") else msg.value)))
                frame = frame or msg.header.frame_id
            elif kind == "app":
                applied.append((st, float(msg.value), ts))
            else:
                lab = parse_label(msg.header.frame_id)
                seg = -1
                if lab is not None:
                    s, t0 = lab
                    segs.setdefault(s.index, (s, t0))
                    seg = s.index
                sent.append((ts, st, float(msg.value), seg))
    if not segs:
        raise BagError(f"{path}: the commands on {_absolute(command_topic)} carry no "
                       f"'{LABEL_PREFIX}' segment labels: not a phaser-ros identify run")
    stamps = np.array(sorted(d[0] for d in disp), dtype=float)
    fs = 1e9 / float(np.median(np.diff(stamps))) if stamps.size > 2 else math.nan
    start_ns = min(t0 for _, t0 in segs.values())
    ordered = [replace(s, t0_s=(t0 - start_ns) * 1e-9) for _, (s, t0) in sorted(segs.items())]
    if len(ordered) != max(segs) + 1:
        notes.append(f"the bag holds {len(ordered)} of {max(segs) + 1} segments (incomplete run)")
    plan_fs = _round_rate(fs)
    plan = Plan(plan_fs, tuple(ordered), (0.0, 0.0))
    rec = pair_samples(disp, applied, sent, start_ns, plan_fs, "bag")
    return plan, rec, frame, notes


def _round_rate(fs: float) -> float:
    """A measured rate rounded to a plausible nominal one (3 significant digits)."""
    if not math.isfinite(fs) or fs <= 0:
        raise IdentificationError(f"cannot infer the sample rate from the stamps ({fs!r} Hz)")
    mag = 10 ** (math.floor(math.log10(fs)) - 2)
    return float(round(fs / mag) * mag)


# ---------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------
def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, float)):
        v = float(v)
        return v if math.isfinite(v) else (None if math.isnan(v) else str(v))
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    return v


def _response_dict(resp: Any) -> dict[str, Any] | None:
    if resp is None:
        return None
    return {"amplitudes": np.asarray(resp.amplitudes).tolist(),
            "frequencies_hz": np.asarray(resp.frequencies_hz).tolist(),
            "gain": np.asarray(resp.gain).tolist(),
            "phase_deg": np.asarray(resp.phase_deg).tolist(),
            "fs_hz": resp.fs_hz}


def response_from_dict(d: dict[str, Any] | None):
    """:class:`~phaser_ros.core.identification.FrequencyResponse` from :func:`_response_dict`."""
    from .core.identification import FrequencyResponse

    if d is None:
        return None
    return FrequencyResponse(np.asarray(d["amplitudes"], dtype=float),
                             np.asarray(d["frequencies_hz"], dtype=float),
                             np.asarray(d["gain"], dtype=float),
                             np.asarray(d["phase_deg"], dtype=float),
                             float(d.get("fs_hz", 0.0)))


def summary_dict(ident: Identification, checks: dict, config: Any = None, model: Any = None
                 ) -> dict[str, Any]:
    """What ``--json`` writes (and ``compare --config`` reads back)."""
    out = {"source": ident.record.source, "plan": ident.plan.to_dict(),
           "transport": ident.record.stats, "checks": checks,
           "response": _response_dict(ident.response),
           "loop_response": _response_dict(ident.loop_response),
           "phase_std_deg": np.asarray(ident.phase_std_deg).tolist(),
           "segments": [dict(index=r.segment.index, kind=r.segment.kind,
                             amplitude=r.segment.amplitude, frequency_hz=r.segment.frequency_hz,
                             gain=r.gain, phase_deg=r.phase_deg, phase_std_deg=r.phase_std_deg,
                             expected=r.expected, received=r.received, held=r.held,
                             drop_percent=100 * r.drop_fraction, y_min=r.y_min, y_max=r.y_max)
                        for r in ident.results]}
    if config is not None:
        out["config"] = config.to_ros_params("controller")["controller"]["ros__parameters"]
        out["design_notes"] = config.notes
    if model is not None:
        out["preisach_model"] = model.to_dict()
    return _jsonable(out)


def format_report(ident: Identification, checks: dict, config: Any = None) -> str:
    """Readable summary: the lag table, the flat band, the checks and the design."""
    resp = ident.response
    lines = [f"identification ({ident.record.source}): {len(ident.plan.segments)} segments, "
             f"{ident.plan.duration_s:.1f} s at {ident.plan.fs_hz:g} Hz"]
    st = ident.record.stats
    if "pairing" in st:
        lines.append(f"  pairing: {st['pairing']}; paired {st.get('paired', 0)} of "
                     f"{st.get('received', 0)} displacement samples, uncertain "
                     f"{st.get('uncertain', 0)}; worst window "
                     f"{checks.get('max_drop_percent', 0):.2f} % lost or held")
    freqs = np.asarray(resp.frequencies_hz)
    lines.append("  phase (deg) per amplitude (rows) and frequency (columns, Hz):")
    lines.append("  " + f"{'A':>8s}" + "".join(f"{f:>10g}" for f in freqs))
    for a, row, srow in zip(resp.amplitudes, np.asarray(resp.phase_deg), ident.phase_std_deg):
        lines.append("  " + f"{a:>8g}" + "".join(f"{p:>10.3f}" for p in row))
    q = checks.get("quasistatic_hz")
    if q and math.isfinite(q[0]):
        lines.append(f"  quasistatic (flat) range {q[0]:g}-{q[1]:g} Hz "
                     f"({checks.get('flat_points', 0)} frequencies)")
    if "lag_deg" in checks:
        lines.append("  phi(A): " + ", ".join(f"{a:g}: {v:.3f}" for a, v in
                                              zip(checks["amplitudes"], checks["lag_deg"]))
                     + f" deg ({checks.get('monotonic', '?')}); max phase std "
                     f"{checks.get('max_phase_std_deg', math.nan):.3g} deg")
    if checks.get("problems"):
        lines.append("  REFUSED:")
        lines.extend(f"   - {p}" for p in checks["problems"])
    if config is not None:
        n = config.notes
        lines.append(f"  design: {config.mode} ({n.get('implementation')}) order {config.order} "
                     f"over {config.band_hz[0]:g}-{config.band_hz[1]:g} Hz, angle "
                     f"{config.angle_deg:.3f} deg, "
                     f"K {config.loop_gain:.4g}, integral {config.integral_hz:.4g} Hz, kff "
                     f"{config.feedforward_gain:.4g}; GM "
                     f"{n.get('gain_margin_db', math.nan):.1f} dB, "
                     f"PM {n.get('phase_margin_deg', math.nan):.0f} deg")
    return "\n".join(lines)


def make_plots(ident: Identification, checks: dict, directory: str, config: Any = None
               ) -> list[str]:
    """Bode plot (gain and phase per amplitude) and phi(A); return the PNG paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(directory, exist_ok=True)
    paths = []
    fig, (axg, axp, axz) = plt.subplots(3, 1, figsize=(8, 9.5), sharex=True,
                                        gridspec_kw=dict(height_ratios=(1.0, 1.0, 0.8)))
    for resp, style, tag in ((ident.response, "o-", ""),
                             (ident.loop_response, ".:", " (margin run)")):
        if resp is None:
            continue
        for a, g, p in zip(resp.amplitudes, np.asarray(resp.gain), np.asarray(resp.phase_deg)):
            axg.loglog(resp.frequencies_hz, g, style, lw=1, ms=4, label=f"A={a:g}{tag}")
            axp.semilogx(resp.frequencies_hz, np.degrees(np.unwrap(np.radians(p))), style, lw=1,
                         ms=4, label=f"A={a:g}{tag}")
            if tag == "":
                axz.semilogx(resp.frequencies_hz, p, style, lw=1, ms=4, label=f"A={a:g}")
    q = checks.get("quasistatic_hz")
    if q and q[0] == q[0]:
        for ax in (axg, axp, axz):
            ax.axvspan(q[0], q[1], color="g", alpha=0.1, label="flat (quasistatic) range")
    axg.set_ylabel("first-harmonic gain (output/input)")
    axp.set_ylabel("phase (deg, unwrapped)")
    axz.set_ylabel("phase, identification grid (deg)")
    axz.set_xlabel("frequency (Hz)")
    axg.set_title(f"Bode plot ({ident.record.source} identification; negative phase = lag)")
    axg.legend(fontsize=7, ncol=2)
    for ax in (axg, axp, axz):
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    paths.append(os.path.join(directory, "identify_bode.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    if "lag_deg" in checks:
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(checks["amplitudes"], checks["lag_deg"], "o-", label="identified phi(A)")
        if config is not None:
            ax.axhline(config.angle_deg, ls="--", lw=1, label="fixed phaser angle")
        ax.set_xlabel("input amplitude A (peak, input units)")
        ax.set_ylabel("quasistatic lag phi(A) (deg)")
        ax.set_title("Lag versus amplitude")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        paths.append(os.path.join(directory, "identify_phi_of_A.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="phaser-ros identify",
        description="Identify a hysteretic actuator by stepped sines (over ROS 2, from a bag, or "
                    "offline on a simulated preset) and write a controller --params-file YAML.")
    src = p.add_argument_group("data source")
    src.add_argument("--from-bag", metavar="BAG", help="analyse a rosbag2 bag of an identify run")
    src.add_argument("--offline", metavar="PRESET", choices=("sma", "piezo"),
                     help="run the plan on the simulated preset in-process (no ROS)")
    src.add_argument("--command-topic", default="command", metavar="T",
                     help="topic the actuator takes its command from (default command)")
    src.add_argument("--displacement-topic", default="displacement", metavar="T",
                     help="topic of the stamped displacement (default displacement)")
    src.add_argument("--applied-topic", default="command_applied", metavar="T",
                     help="the actuator's echo of the applied command, if it publishes one "
                          "(exact pairing); otherwise the pairing is inferred by time")
    plan = p.add_argument_group("plan (defaults: the simulated preset's, as phaser-ros reproduce)")
    plan.add_argument("--preset", choices=("sma", "piezo"),
                      help="plan and design defaults of a simulated preset (default: detected from "
                           "the displacement frame_id)")
    plan.add_argument("--amplitudes", type=float, nargs="+", metavar="A",
                      help="identification amplitudes, peak command (input units)")
    plan.add_argument("--frequencies", type=float, nargs="+", metavar="F",
                      help="identification frequencies (Hz)")
    plan.add_argument("--band-hz", type=float, nargs=2, metavar=("F1", "F2"),
                      help="operational band of the phaser (Hz)")
    plan.add_argument("--rate-hz", type=float, help="the actuator's sample rate (Hz)")
    plan.add_argument("--settle-periods", type=int, default=1,
                      help="identification: periods discarded per cell (default 1)")
    plan.add_argument("--measure-periods", type=int, default=2,
                      help="identification: whole periods integrated per cell (default 2)")
    plan.add_argument("--margin-amplitudes", type=float, nargs="*", metavar="A",
                      help="margin-run amplitudes (empty: no margin runs)")
    plan.add_argument("--margin-frequencies", type=float, nargs="*", metavar="F",
                      help="margin-run frequencies (Hz), up to near Nyquist")
    plan.add_argument("--margin-periods", type=int, nargs=2, default=(4, 4), metavar=("S", "M"),
                      help="margin runs: settling and measured periods (default 4 4)")
    plan.add_argument("--margin-min-settle-s", type=float, default=0.1,
                      help="margin runs: least settling time, s (resonance ring-down)")
    plan.add_argument("--quick", action="store_true", help="the reduced plan (reproduce --quick)")
    des = p.add_argument_group("design")
    des.add_argument("--mode", choices=("auto", "gain_only", "fixed", "variable",
                                        "feedforward_fixed", "feedforward_variable",
                                        "inverse_preisach", "inverse_preisach_fixed",
                                        "inverse_preisach_variable"), default=None,
                     help="the mode whose design is written: auto = the recommended one "
                          "(lowest simulated M + 0.5 max|r-y| among those searched)")
    des.add_argument("--extra-delay-ms", type=float, default=ROS_EXTRA_DELAY_S * 1e3,
                     help="loop delay beyond one period for the margins (ms; default "
                          "%(default)g, the ROS graph's measured latency p99)")
    des.add_argument("--operating-hz", type=float, nargs=2, metavar=("F1", "F2"),
                     help="frequencies the loop must serve (Hz; default the preset's tests)")
    des.add_argument("--nominal-amplitude", type=float,
                     help="design amplitude, peak command (input units)")
    des.add_argument("--command-limit", type=float, help="the driver's limit on |u| (input units)")
    des.add_argument("--params-file", metavar="YAML",
                     help="a parameter file the controller node takes (e.g. config/piezo.yaml, "
                          "or one identify wrote): its controller section supplies the driver "
                          "limit (the smaller of |command_min|, |command_max|) and the rate "
                          "unless --command-limit / --rate-hz are given")
    des.add_argument("--flat-tol-deg", type=float, default=1.0,
                     help="flatness tolerance of the quasistatic range (deg, default 1)")
    des.add_argument("--max-phase-std-deg", type=float, default=0.25,
                     help="refuse when a quasistatic phase is noisier than this (deg)")
    des.add_argument("--max-drop-percent", type=float, default=5.0,
                     help="refuse when a window lost or held more samples than this (%%)")
    des.add_argument("--max-uncertain-percent", type=float, default=5.0,
                     help="refuse when more inferred pairs than this are uncertain (no echo)")
    des.add_argument("--allow-extrapolated-margins", action="store_true",
                     help="design without data near Nyquist (stability margins extrapolated)")
    out = p.add_argument_group("outputs")
    out.add_argument("--out", metavar="YAML", help="controller parameter file to write")
    out.add_argument("--json", metavar="FILE",
                     help="identification data, checks, design and the fitted Preisach model "
                          "(default: next to --out, .identification.json)")
    out.add_argument("--plots", metavar="DIR", help="write the Bode and phi(A) plots (PNG)")
    out.add_argument("--save-bag", metavar="DIR", help="ROS run: also write a rosbag2 bag")
    saf = p.add_argument_group("safety (ROS run)")
    saf.add_argument("--max-amplitude", type=float,
                     help="refuse plans above this peak command (default: the driver limit)")
    saf.add_argument("--max-displacement", type=float,
                     help="abort when |y - y_rest| exceeds this (output units)")
    saf.add_argument("--rest-command", type=float, default=0.0,
                     help="command at rest (input units, default 0)")
    saf.add_argument("--ramp-s", type=float, default=0.5,
                     help="ramp to rest on exit, abort or Ctrl-C (s, default 0.5)")
    saf.add_argument("--stall-timeout-s", type=float, default=1.0,
                     help="abort when no displacement arrives for this long (s)")
    saf.add_argument("--discovery-timeout-s", type=float, default=20.0,
                     help="wait this long for the actuator (s)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="P",
                   help="ROS run: ask for SCHED_FIFO priority P for this process (0 = normal); "
                        "cuts late commands on a loaded machine, needs the privilege")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    return p


def _detect_preset(args, command_topic: str, displacement_topic: str
                   ) -> tuple[str | None, float | None]:
    """Preset and rate from the actuator's displacement frame_id and stamps (ROS)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from msg_defs.msg import StampedScalar
    from .core.transducer import PRESETS
    from .ros.runtime import make_executor

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("identify_probe", context=ctx)
        seen: list = []
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                         reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)
        def on_sample(m) -> None:
            seen.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.header.frame_id))

        node.create_subscription(StampedScalar, displacement_topic, on_sample, qos)
        ex = make_executor(context=ctx)
        ex.add_node(node)
        end = time.monotonic() + args.discovery_timeout_s
        while time.monotonic() < end and len(seen) < 50:
            ex.spin_once(timeout_sec=0.05)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    if len(seen) < 3:
        raise IdentificationError(
            f"no actuator: {len(seen)} samples on {displacement_topic!r} in "
            f"{args.discovery_timeout_s:g} s (is it running on this ROS_DOMAIN_ID?)")
    frame = seen[-1][1]
    st = np.array([s for s, _ in seen], dtype=float)
    fs = _round_rate(1e9 / float(np.median(np.diff(st))))
    return (frame if frame in PRESETS else None), fs


def _build_plan(args, preset: str | None, fs: float | None) -> Plan:
    from .core.transducer import PRESETS

    custom = any(v is not None for v in (args.amplitudes, args.frequencies, args.band_hz,
                                         args.margin_amplitudes, args.margin_frequencies))
    if fs is not None and args.rate_hz is None and preset is not None:
        nominal = PRESETS[preset].fs_hz
        if abs(fs / nominal - 1.0) > 0.2:
            raise IdentificationError(
                f"the {preset} actuator delivers {fs:.4g} samples/s, its preset rate is "
                f"{nominal:g} Hz: "
                "an overloaded machine (skipped cycles) or a different rate_hz; pass --rate-hz "
                "(and a plan) if the rate is intended")
        fs = nominal
    if preset is not None and not custom:
        plan = default_plan(preset, quick=args.quick)
        if args.rate_hz is not None and abs(args.rate_hz - plan.fs_hz) > 1e-6 * plan.fs_hz:
            raise IdentificationError(
                f"--rate-hz {args.rate_hz:g} differs from the {preset} plan's {plan.fs_hz:g} Hz: "
                "pass "
                "the plan explicitly (--amplitudes, --frequencies, --band-hz)")
        if args.settle_periods != 1 or args.measure_periods != 2:
            plan = custom_plan(plan.fs_hz, sorted({s.amplitude for s in plan.of_kind("id")}),
                               sorted({s.frequency_hz for s in plan.of_kind("id")}), plan.band_hz,
                               settle_periods=args.settle_periods,
                               measure_periods=args.measure_periods, preset=preset,
                               design_options=plan.design,
                               **_margin_kwargs(plan))
        return plan
    info = PRESETS.get(preset) if preset else None
    rate = args.rate_hz or fs or (info.fs_hz if info else None)
    if rate is None:
        raise IdentificationError("--rate-hz is required (unknown actuator)")
    band = args.band_hz or (info.band_hz if info else None)
    if band is None:
        raise IdentificationError("--band-hz is required (unknown actuator)")
    amps = args.amplitudes or (list(info.amplitudes) if info else None)
    if not amps:
        raise IdentificationError("--amplitudes is required (unknown actuator)")
    freqs = args.frequencies or list(np.geomspace(band[0], band[1], 5))
    m_amps = args.margin_amplitudes if args.margin_amplitudes is not None else []
    m_freqs = args.margin_frequencies or []
    design_opts: dict[str, Any] = {}
    if info is not None:
        base = default_plan(preset)
        design_opts = dict(base.design)
        design_opts.update(nominal_amplitude=info.nominal_amplitude)
    return custom_plan(float(rate), sorted(amps), sorted(freqs), tuple(band),
                       settle_periods=args.settle_periods, measure_periods=args.measure_periods,
                       margin_amplitudes=m_amps, margin_hf_hz=sorted(m_freqs),
                       margin_hf_periods=tuple(args.margin_periods),
                       margin_min_settle_s=args.margin_min_settle_s,
                       preset=preset, design_options=design_opts)


def _margin_kwargs(plan: Plan) -> dict[str, Any]:
    segs = plan.of_kind("margin")
    if not segs:
        return {}
    amps = sorted({s.amplitude for s in segs})
    first = [s for s in segs if s.amplitude == amps[0]]
    lf = [s.frequency_hz for s in first if (s.settle_periods, s.measure_periods) == (1, 2)]
    hf = [s for s in first if (s.settle_periods, s.measure_periods) != (1, 2)]
    out: dict[str, Any] = dict(margin_amplitudes=amps, margin_lf_hz=lf)
    if hf:
        out.update(margin_hf_hz=[s.frequency_hz for s in hf],
                   margin_hf_periods=(hf[0].settle_periods, hf[0].measure_periods))
    return out


def _read_params_file(path: str):
    """The controller configuration in a ``--params-file`` the controller node takes."""
    import yaml

    from .core.design import ControllerConfig

    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"--params-file {path}: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"--params-file {path}: not a ROS 2 parameter file")
    try:
        return ControllerConfig.from_ros_params(doc)
    except ValueError as exc:
        raise ValueError(f"--params-file {path}: {exc}") from None


def main(argv: list[str] | None = None) -> int:
    """``phaser-ros identify ...`` (see ``--help``); exit 0 on a written design.

    Exit status: 0 design written; 1 data refused (the reasons are printed);
    2 bad arguments, no actuator, unreadable bag; 3 aborted run (safety,
    interrupt), the actuator returned to rest.
    """
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    from .core.transducer import PRESETS

    t_start = time.monotonic()
    if args.params_file:
        try:
            base_cfg = _read_params_file(args.params_file)
        except ValueError as exc:
            print(f"phaser-ros identify: {exc}", file=sys.stderr)
            return 2
        if args.command_limit is None:
            args.command_limit = min(abs(base_cfg.command_min), abs(base_cfg.command_max))
        if args.rate_hz is None:
            args.rate_hz = base_cfg.rate_hz
    try:
        if args.from_bag:
            from .bag.io import BagError

            try:
                seg_plan, record, frame, notes = read_bag(args.from_bag, args.command_topic,
                                                          args.displacement_topic,
                                                          args.applied_topic)
            except BagError as exc:
                print(f"phaser-ros identify: {exc}", file=sys.stderr)
                return 2
            for n in notes:
                print(f"note: {n}", file=sys.stderr)
            preset = args.preset or (frame if frame in PRESETS else None)
            base = _build_plan(args, preset, seg_plan.fs_hz) if (preset or args.band_hz) else None
            band = tuple(args.band_hz) if args.band_hz else (base.band_hz if base else None)
            if band is None:
                print("phaser-ros identify: --band-hz is required (the bag names no preset)",
                      file=sys.stderr)
                return 2
            plan = Plan(seg_plan.fs_hz, seg_plan.segments, band, preset,
                        dict(base.design) if base else {})
        elif args.offline:
            preset = args.offline
            plan = _build_plan(args, preset, None)
            record = None
        else:
            preset, fs = _detect_preset(args, args.command_topic, args.displacement_topic)
            if args.preset:
                preset = args.preset
            plan = _build_plan(args, preset, args.rate_hz or fs)
            record = None
        limit = args.max_amplitude
        if limit is None:
            lim = args.command_limit or (PRESETS[preset].command_limit if preset else None)
            if lim is None and not args.from_bag:
                print("phaser-ros identify: --max-amplitude (or --command-limit) is required for "
                      "an unknown actuator", file=sys.stderr)
                return 2
            limit = lim
        if limit is not None and plan.max_amplitude > limit * (1 + 1e-12) and not args.from_bag:
            print(f"phaser-ros identify: the plan reaches {plan.max_amplitude:g}, above the "
                  f"amplitude limit {limit:g}; refusing (lower the amplitudes or raise "
                  "--max-amplitude)",
                  file=sys.stderr)
            return 2
        if args.offline:
            from .core.transducer import make_transducer

            record = simulate_plan(make_transducer(preset, fs_hz=plan.fs_hz), plan)
        elif not args.from_bag:
            if args.rt_priority > 0:
                from .ros.runtime import realtime_process

                print(f"identify: {realtime_process(args.rt_priority)}", file=sys.stderr)
            print(f"identify: {preset or 'unknown'} actuator at {plan.fs_hz:g} Hz, "
                  f"{len(plan.segments)} segments, {_hms(plan.duration_s)} of excitation "
                  f"(max amplitude {plan.max_amplitude:g})", file=sys.stderr)
            runner = RosIdentifier(plan, args.command_topic, args.displacement_topic,
                                   args.applied_topic, max_displacement=args.max_displacement,
                                   rest_command=args.rest_command, ramp_s=args.ramp_s,
                                   stall_timeout_s=args.stall_timeout_s,
                                   discovery_timeout_s=args.discovery_timeout_s,
                                   save_bag=args.save_bag, progress=not args.no_progress)
            import signal

            def _terminate(signum, frame):  # SIGTERM: the same clean stop as Ctrl-C
                raise KeyboardInterrupt

            main_thread = threading.current_thread() is threading.main_thread()
            previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
            try:
                record = runner.run()
            except IdentificationError as exc:
                print(f"phaser-ros identify: {exc}", file=sys.stderr)
                return 3 if runner.abort_reason else 2
            except KeyboardInterrupt:  # before the plan started: nothing moved yet
                print("phaser-ros identify: interrupted before the run; the actuator was sent "
                      "the rest command", file=sys.stderr)
                return 3
            finally:
                if main_thread:
                    signal.signal(signal.SIGTERM, previous)
    except (IdentificationError, ValueError) as exc:
        print(f"phaser-ros identify: {exc}", file=sys.stderr)
        return 2
    try:
        ident = analyse(record, plan)
    except IdentificationError as exc:
        print(f"phaser-ros identify: refused: {exc}", file=sys.stderr)
        return 1
    nominal = args.nominal_amplitude or plan.design.get("nominal_amplitude") or (
        PRESETS[preset].nominal_amplitude if preset else None)
    checks = check(ident, flat_tol_deg=args.flat_tol_deg, max_drop_percent=args.max_drop_percent,
                   max_phase_std_deg=args.max_phase_std_deg, nominal_amplitude=nominal,
                   max_uncertain_percent=args.max_uncertain_percent,
                   min_margin_fraction=None if args.allow_extrapolated_margins else 0.3)
    config = model = None
    if checks["ok"]:
        mode = args.mode if args.mode is not None else (plan.design.get("mode") or "auto")
        try:
            model = fit_model(ident, tuple(checks["quasistatic_hz"]))
        except (ValueError, IdentificationError) as exc:
            print(f"note: no Preisach model fitted ({exc}); the loop is chosen in the "
                  "frequency domain and no inverse_preisach mode is designed", file=sys.stderr)
        json_out = args.json or (str(Path(args.out).with_suffix(".identification.json"))
                                 if args.out else None)
        try:
            config = design(ident, mode=mode if mode else "auto", model=model,
                            model_file=str(Path(json_out).resolve()) if json_out else "",
                            extra_delay_s=args.extra_delay_ms * 1e-3,
                            operating_hz=tuple(args.operating_hz) if args.operating_hz else None,
                            nominal_amplitude=args.nominal_amplitude,
                            command_limit=args.command_limit or (
                                None if preset else args.max_amplitude))
        except ValueError as exc:
            checks["ok"] = False
            checks["problems"] = [f"the design failed: {exc}"]
        if config is not None:
            config = config.replace(notes={
                "identified_by": f"phaser-ros identify ({record.source})",
                "preset": preset or "unknown"})
    print(format_report(ident, checks, config))
    json_path = args.json or (str(Path(args.out).with_suffix(".identification.json"))
                              if args.out else None)
    if json_path:
        with open(json_path, "w", encoding="utf-8") as fh:
            json.dump(summary_dict(ident, checks, config, model), fh, indent=1)
        print(f"wrote {json_path}")
    if args.plots:
        for path in make_plots(ident, checks, args.plots, config):
            print(f"wrote {path}")
    if not checks["ok"]:
        print("phaser-ros identify: no design written: " + "; ".join(checks["problems"]),
              file=sys.stderr)
        return 1
    if args.out:
        config.write_yaml(args.out)
        print(f"wrote {args.out} (use: --ros-args --params-file {args.out})")
    print(f"runtime {time.monotonic() - t_start:.1f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
