"""``phaser-ros reproduce``: the paper's two experiments, offline (no ROS).

Cruz-Hernández & Hayward (2001), Sec. VIII, on the simulated transducers of
:mod:`phaser_ros.core.transducer`:

**SMA (Sec. VIII-A).**  Stepped-sine identification at the preset's
amplitudes -> quasistatic lag (38 deg); :func:`~phaser_ros.core.design.design_controller`
with a fixed lead phaser (the paper's choice for this actuator); open loop
(input ``u``, output ``y``) at the nominal amplitude vs the closed loop
(reference ``r``, output ``y``) with the phaser and with the same loop
without it (``gain_only``), at the test frequencies; first-harmonic
closed-loop bandwidth against the open-loop one, with the driver's full
command limit and with the command limited to the nominal amplitude.

**PZT (Sec. VIII-B).**  Identification at the 1:7 amplitudes -> phi(A);
one design (a variable phaser); the *same* loop run with no phaser, the
fixed phaser at the nominal angle, the variable phaser (both magnitude
estimators) and the ideal phaser, on the Fig. 18 signal as stepped plateaus
and at the two points of Fig. 22, plus the continuously decaying Fig. 18
signal reported apart.

What is measured
----------------
* ``M`` (and ``L``) per loop (:mod:`phaser_ros.core.measures`) on the pair the
  experiment is about: ``(u, y)`` open loop, ``(r, y)`` closed loop; loops
  are max -> min -> max of the first coordinate.  The first loop of a sine
  (the initial curve of the hysteresis and the loop's start-up) is dropped
  for every controller alike; on the plateau signal the loops *on the
  plateaus* count (each plateau holds 3 whole loops; transitions excluded).
  Reported values are means over the counted loops.
* Closed-loop reference amplitudes are those the open-loop plant produces at
  the corresponding input amplitude (``g(A)·A`` with ``g`` the identified
  first-harmonic gain), so the plant sees about the same input as in the
  open-loop experiment.  The SMA's output saturates at the nominal input;
  its closed-loop reference spans 90 % of the open-loop output range around
  its centre (a trackable set point).
* ``hf_ratio``: the command's content above five times the test frequency
  (peak-equivalent amplitude from the detrended, Hann-windowed spectrum of
  the whole periods after the first) over its first-harmonic amplitude.  It
  counts the command's harmonics, which a loop that cancels hysteresis
  *must* contain (the inverse of a loop with flat segments after each
  reversal has a jump there); ``chatter_ratio`` is the same with the
  harmonics of the test frequency left out, i.e. what is not locked to the
  reference -- a limit cycle or chatter.
* ``PZT mean M_variable <= 0.7 x mean M_fixed`` (the paper's "the variable
  phaser is better") holds only for a weak loop: with the strongest loop the
  design procedure finds under GM 6 dB / PM 45 deg / Ms 2 (even without notch
  and lag compensator) the feedback removes most of the 1.5-4 deg lag and
  the two phasers come within a few per cent (measured ratio ~0.97); a known
  failure, kept visible (``tests/test_reproduce.py``).
* Bandwidth: the frequency where the first-harmonic gain (``|Y1/U1|`` open
  loop at the nominal input, ``|Y1/R1|`` closed loop at the test reference
  amplitude) first falls 3 dB below its low-frequency value, interpolated in
  log frequency on a stepped-sine grid.

What ``M_ideal`` is
-------------------
The ideal phaser is non-causal: inside a causal loop, where its input (the
error) depends on its own past output, it is ill-posed.  But the loop's
feed-forward term acts on the *reference*, which the experiment knows in
advance, and there the ideal phaser is well posed.  ``M_ideal`` is the
same closed loop -- same gains, roll-off, limits, sample delay -- in which
the phaser's action on the feed-forward ``kff·r`` is done by the ideal
phaser (:meth:`~phaser_ros.core.phasers.IdealPhaser.apply_variable`) at the
exact lag ``theta(A)`` of the amplitude being played (the identified table,
at a table amplitude exactly), and the phaser on the feedback correction is
the variable lead scheduled by that exact amplitude instead of an estimate.
What the causal variable phaser loses against it is therefore what its
approximation and its magnitude estimation cost; what remains in ``M_ideal``
is the harmonic distortion the first-harmonic phase cannot remove, the
amplitude-dependent plant gain and the loop's own one-sample delay.

Run ``phaser-ros reproduce --help``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any, Callable, Sequence

import numpy as np

from ..core.excitation import FULL, QUICK, ExperimentPlan
from ..core.design import inband_gains
from ..jsonable import jsonable

__all__ = [
    "stepped_sine_preset",
    "design_for",
    "sma_experiment",
    "piezo_experiment",
    "run",
    "format_table",
    "acceptance",
    "make_plots",
    "hf_ratio",
    "chatter_ratio",
    "bandwidth_hz",
    "main",
]


# ---------------------------------------------------------------------------
# plans
# ---------------------------------------------------------------------------
#: the paper's Fig. 22 points (amplitude in the paper's units over a 1..7
#: input range, frequency in Hz), scaled to the preset's 1:7 range
PAPER_POINTS = ((1.0, 1.0), (3.0, 0.5))
PAPER_RANGE_TOP = 7.0


# ---------------------------------------------------------------------------
# measurements
# ---------------------------------------------------------------------------
def _mean_loops(x: np.ndarray, y: np.ndarray, fs: float, keep: Callable[[Any], bool]
                ) -> tuple[float, float, int]:
    """Mean M and L over the loops of (x, y) that ``keep`` accepts."""
    from ..core.measures import loop_measures

    loops = [lp for lp in loop_measures(x, y, fs) if keep(lp)]
    if not loops:
        return math.nan, math.nan, 0
    return (float(np.mean([lp.M for lp in loops])), float(np.mean([lp.L for lp in loops])),
            len(loops))


def _after_first_loop(period_samples: float) -> Callable[[Any], bool]:
    """Keep the loops starting after the first whole period of a sine."""
    first = 0.5 * period_samples + period_samples - 2  # the first max is at P/2
    return lambda lp: lp.start >= first


from ..core.spectra import chatter_ratio, hf_ratio  # noqa: E402,F401  (re-exported)


def bandwidth_hz(freqs_hz: Sequence[float], gains: Sequence[float]) -> tuple[float, bool]:
    """-3 dB frequency of a first-harmonic gain curve (relative to its first point).

    Returns ``(f, reached)``: the first crossing below ``gain[0]/sqrt(2)``,
    interpolated in log f; if the curve never falls that low, the last
    frequency and ``False`` (the bandwidth is at least that).
    """
    f = np.asarray(freqs_hz, dtype=float)
    g = np.asarray(gains, dtype=float)
    ref = g[0] / math.sqrt(2.0)
    below = np.flatnonzero(g < ref)
    if below.size == 0:
        return float(f[-1]), False
    i = int(below[0])
    if i == 0:
        return float(f[0]), True
    lg0, lg1 = math.log(g[i - 1]), math.log(max(g[i], 1e-300))
    w = (math.log(ref) - lg0) / (lg1 - lg0)
    return float(math.exp(math.log(f[i - 1]) + w * (math.log(f[i]) - math.log(f[i - 1])))), True


def _loop_response(plant: Any, amplitudes: Sequence[float], low_hz: Sequence[float],
                   high_hz: Sequence[float], fs: float, high_settle: int = 4,
                   high_measure: int = 4) -> Any:
    """Stepped sine over a wide grid, few periods at low and more at high frequency."""
    from ..core.identification import FrequencyResponse, stepped_sine

    lo = stepped_sine(plant, amplitudes, low_hz, fs, settle_periods=1, measure_periods=2)
    hi = stepped_sine(plant, amplitudes, high_hz, fs, settle_periods=high_settle,
                      measure_periods=high_measure)
    f = np.concatenate([lo.frequencies_hz, hi.frequencies_hz])
    order = np.argsort(f)
    return FrequencyResponse(lo.amplitudes, f[order],
                             np.hstack([lo.gain, hi.gain])[:, order],
                             np.hstack([lo.phase_deg, hi.phase_deg])[:, order], fs)


def _unsaturated_bw(freqs: Sequence[float], gains: Sequence[float], u_peak: Sequence[float],
                    limit: float) -> float:
    """Highest grid frequency up to which the gain is within -3 dB and the command below limit."""
    f_ok = float(freqs[0])
    for f, g, u in zip(freqs, gains, u_peak):
        if g < gains[0] / math.sqrt(2.0) or u >= limit * (1 - 1e-9):
            break
        f_ok = float(f)
    return f_ok


# ---------------------------------------------------------------------------
# identification and design (shared with tools that write the ROS configs)
# ---------------------------------------------------------------------------
def stepped_sine_preset(preset: str, plan: ExperimentPlan = FULL) -> tuple[Any, Any]:
    """Identify a preset transducer as the reproduction does (Sec. VIII-C step 1).

    Returns ``(response, loop_response)``: the stepped-sine response at the
    preset's amplitudes over the in-band plan frequencies (for the lag table
    and the feed-forward), and the margin run -- the nominal amplitude, the
    largest identified one (PZT) or a third of the command limit (SMA), and
    the command limit, from the band's lower edge to near Nyquist (dense
    around a resonance) -- for :func:`~phaser_ros.core.design.design_controller`'s
    ``loop_responses``.
    """
    from ..core.identification import stepped_sine
    from ..core.transducer import PRESETS, make_transducer

    if preset not in ("sma", "piezo"):
        raise ValueError(f"preset must be 'sma' or 'piezo', got {preset!r}")
    info = PRESETS[preset]
    fs = float(info.fs_hz)
    plant = make_transducer(preset)
    a0 = float(info.nominal_amplitude)
    cmd = float(info.command_limit)
    f1, f2 = (float(v) for v in info.band_hz)
    if preset == "sma":
        resp = stepped_sine(plant, info.amplitudes, plan.sma_id_hz, fs, settle_periods=1,
                            measure_periods=2)
        loop = _loop_response(plant, [a0, cmd / 3.0, cmd], np.geomspace(f1, f2, plan.sma_lf_points),
                              np.geomspace(2.0 * f2, 0.475 * fs, plan.sma_hf_points), fs)
        return resp, loop
    amps_all = tuple(float(a) for a in info.amplitudes)
    amps = amps_all if plan.piezo_amplitudes is None else tuple(
        amps_all[i] for i in plan.piezo_amplitudes)
    resp = stepped_sine(plant, amps, plan.piezo_id_hz, fs, settle_periods=1, measure_periods=2)
    res_hz = float(info.resonance_hz or 0.3 * fs)
    hf_f = np.union1d(np.geomspace(2.0 * f2, 0.49 * fs, plan.piezo_hf_points),
                      np.linspace(0.75 * res_hz, min(1.3 * res_hz, 0.49 * fs), 23))
    loop = _loop_response(plant, [a0, amps[-1], cmd], np.geomspace(f1, f2, plan.piezo_lf_points),
                          hf_f[hf_f > f2 * 1.01], fs, high_settle=20, high_measure=5)
    return resp, loop


def design_for(preset: str, plan: ExperimentPlan = FULL) -> tuple[Any, Any]:
    """Identify and design as the reproduction does; return ``(response, ControllerConfig)``.

    SMA: fixed phaser (the paper's SMA experiment), operating range the test
    frequencies.  PZT: the variable phaser (the paper's PZT experiment), operating
    range the Fig. 18 plateau frequencies and the test frequencies.
    """
    from ..core.design import design_controller
    from ..core.transducer import PRESETS

    info = PRESETS[preset] if preset in ("sma", "piezo") else None
    resp, loop = stepped_sine_preset(preset, plan)
    tests = tuple(float(f) for f in info.test_frequencies_hz)
    if preset == "sma":
        return resp, design_controller(resp, info, loop_responses=[loop],
                                       operating_hz=(min(tests), max(tests)), mode="fixed")
    f_lo, f_hi = (float(v) for v in plan.fig18_hz)
    op = (min(f_lo, min(tests)), max(f_hi, max(tests)))
    # the paper's loop (Fig. 9: phaser in tandem, loop gain, here with integral action and
    # a roll-off) -- no notch or lag compensator: with those the loop alone removes the
    # piezo's 1.5-4 deg lag and the phasers tie (phaser-ros compare shows that)
    return resp, design_controller(resp, info, loop_responses=[loop], operating_hz=op,
                                   mode="variable", elements=("rolloff",))


# ---------------------------------------------------------------------------
# SMA
# ---------------------------------------------------------------------------
def _sma_open_loop(plant: Any, tests: Sequence[float], a0: float, fs: float,
                   plan: ExperimentPlan) -> tuple[dict[str, list], dict[str, Any]]:
    """Open loop at the nominal amplitude: M, L, lag and output range per test frequency."""
    from ..core.measures import first_harmonic_lag_deg
    from ..core.signals import sine

    out: dict[str, list] = {k: [] for k in ("M", "L", "lag", "y_lo", "y_hi")}
    traces: dict[str, Any] = {}
    for f in tests:
        _, u = sine(a0, f, plan.sma_periods / f, fs)
        y = plant(u)
        p = fs / f
        m, l_, _ = _mean_loops(u, y, fs, _after_first_loop(p))
        s = int(round(p))
        out["M"].append(m)
        out["L"].append(l_)
        out["lag"].append(first_harmonic_lag_deg(u[s:], y[s:], fs, f))
        out["y_lo"].append(float(y[s:].min()))
        out["y_hi"].append(float(y[s:].max()))
        traces[f"open_{f:g}"] = (u[s:], y[s:])
    return out, traces


def _sma_closed_loops(plant: Any, cfg: Any, tests: Sequence[float], centre: float,
                      ref_amp: float, cmd: float, fs: float, plan: ExperimentPlan,
                      traces: dict[str, Any]) -> dict[str, dict[str, list]]:
    """Fixed phaser and gain_only, the same loop: M, L, lag, hf/chatter ratios, command peak."""
    from ..core.control import simulate_closed_loop
    from ..core.design import make_controller
    from ..core.measures import first_harmonic_lag_deg
    from ..core.signals import sine

    cl: dict[str, dict[str, list]] = {}
    for mode in ("fixed", "gain_only"):
        acc = {k: [] for k in ("M", "L", "lag", "hf", "chatter", "u_peak")}
        for f in tests:
            ctl = make_controller(cfg, mode=mode, command_min=-cmd, command_max=cmd)
            _, r = sine(ref_amp, f, plan.sma_periods / f, fs, offset=centre)
            res = simulate_closed_loop(ctl, plant, r)
            p = fs / f
            m, l_, _ = _mean_loops(r, res["y"], fs, _after_first_loop(p))
            s = int(round(p))
            acc["M"].append(m)
            acc["L"].append(l_)
            acc["lag"].append(first_harmonic_lag_deg(r[s:], res["y"][s:], fs, f))
            acc["hf"].append(hf_ratio(res["u"], fs, f))
            acc["chatter"].append(chatter_ratio(res["u"], fs, f))
            acc["u_peak"].append(float(np.max(np.abs(res["u"][s:]))))
            traces[f"{mode}_{f:g}"] = (r[s:], res["y"][s:], res["u"][s:])
        cl[mode] = acc
    return cl


def _sma_bandwidths(plant: Any, cfg: Any, bw_f: np.ndarray, a0: float, centre: float,
                    ref_amp: float, cmd: float, nominal_cmd: float, fs: float
                    ) -> tuple[float, dict, dict[str, list]]:
    """First-harmonic bandwidths by stepped sine: open loop, and each closed loop at the
    command limit and at the nominal command limit.  Returns ``(open-loop bandwidth,
    {(mode, 'limit'|'nominal'): figures}, {curve name: gains})``."""
    from ..core.control import simulate_closed_loop
    from ..core.design import make_controller
    from ..core.identification import lockin_gain_phase
    from ..core.signals import sine

    def sweep(fn):
        gains, upk = [], []
        for f in bw_f:
            p = fs / f
            n_set = max(3, int(math.ceil(2.0 * f)))  # >= 3 periods and >= 2 s settling
            n_per = n_set + 3
            g, u_pk = fn(f, n_per, int(round(n_set * p)))
            gains.append(g)
            upk.append(u_pk)
        return gains, upk

    def ol_point(f, n_per, s):
        _, u = sine(a0, f, n_per / f, fs)
        y = plant(u)
        return lockin_gain_phase(u[s:], y[s:], fs, f)[0], a0

    def cl_point(mode, limit):
        def fn(f, n_per, s):
            ctl = make_controller(cfg, mode=mode, command_min=-limit, command_max=limit)
            _, r = sine(ref_amp, f, n_per / f, fs, offset=centre)
            res = simulate_closed_loop(ctl, plant, r)
            return (lockin_gain_phase(r[s:] - centre, res["y"][s:], fs, f)[0],
                    float(np.max(np.abs(res["u"][s:]))))
        return fn

    g_ol, _ = sweep(ol_point)
    bw_ol, _ = bandwidth_hz(bw_f, g_ol)
    curves = {"open_loop": g_ol}
    bws = {}
    for mode in ("fixed", "gain_only"):
        for tag, lim in (("limit", cmd), ("nominal", nominal_cmd)):
            g, upk = sweep(cl_point(mode, lim))
            bw, reached = bandwidth_hz(bw_f, g)
            i_bw = int(np.searchsorted(bw_f, bw)) if reached else len(bw_f) - 1
            bws[(mode, tag)] = dict(bandwidth_hz=bw, reached=reached,
                                    peak_gain=float(np.max(np.asarray(g) / g[0])),
                                    command_peak_at_bandwidth=float(upk[min(i_bw, len(upk) - 1)]))
            curves[f"{mode}_{tag}"] = g
            bws[(mode, tag)]["command_peak_by_frequency"] = [float(v) for v in upk]
    return bw_ol, bws, curves


def sma_experiment(plan: ExperimentPlan = FULL, keep_traces: bool = False) -> dict[str, Any]:
    """Run the SMA experiment (Sec. VIII-A); return the ``sma`` result dictionary."""
    from ..core.transducer import PRESETS, make_transducer

    info = PRESETS["sma"]
    fs = float(info.fs_hz)
    plant = make_transducer("sma")
    a0 = float(info.nominal_amplitude)
    cmd = float(info.command_limit)
    tests = tuple(float(f) for f in info.test_frequencies_hz)
    resp, cfg = design_for("sma", plan)
    out: dict[str, Any] = {"identified_lag_deg": cfg.notes["lag_at_nominal_deg"],
                           "test_frequencies_hz": list(tests),
                           "nominal_amplitude": a0,
                           "command_limit": cmd,
                           "nominal_command_limit": float(info.nominal_command_limit)}
    ol, traces = _sma_open_loop(plant, tests, a0, fs, plan)
    ol_m, ol_l, ol_lag, y_lo, y_hi = (ol[k] for k in ("M", "L", "lag", "y_lo", "y_hi"))
    centre = 0.5 * (max(y_hi) + min(y_lo))
    ref_amp = 0.9 * 0.5 * (min(y_hi) - max(y_lo))
    cl = _sma_closed_loops(plant, cfg, tests, centre, ref_amp, cmd, fs, plan, traces)
    bw_f = np.geomspace(0.1, 0.45 * fs, plan.sma_bw_points)
    bw_ol, bws, curves = _sma_bandwidths(plant, cfg, bw_f, a0, centre, ref_amp, cmd,
                                         float(info.nominal_command_limit), fs)
    fx, go = cl["fixed"], cl["gain_only"]
    out["open_loop"] = {"M": float(np.mean(ol_m)), "L": float(np.mean(ol_l)),
                        "lag_deg": float(np.mean(ol_lag)), "bandwidth_hz": bw_ol,
                        "M_by_frequency": ol_m, "L_by_frequency": ol_l,
                        "lag_deg_by_frequency": ol_lag, "input_amplitude": a0,
                        "output_range": [min(y_lo), max(y_hi)]}
    b = bws[("fixed", "limit")]
    out["closed_loop"] = {"M": float(np.mean(fx["M"])), "L": float(np.mean(fx["L"])),
                          "residual_lag_deg": fx["lag"], "bandwidth_hz": b["bandwidth_hz"],
                          "bandwidth_reached": b["reached"], "peak_gain": b["peak_gain"],
                          "command_peak_at_bandwidth": b["command_peak_at_bandwidth"],
                          "command_peak_by_frequency": b["command_peak_by_frequency"],
                          "unsaturated_bandwidth_hz": _unsaturated_bw(
                              bw_f, curves["fixed_limit"], b["command_peak_by_frequency"], cmd),
                          "command_peak_at_10x_open_loop_bandwidth": float(np.interp(
                              math.log(10.0 * bw_ol), np.log(bw_f),
                              b["command_peak_by_frequency"])),
                          "hf_ratio": float(max(fx["hf"])), "hf_ratio_by_frequency": fx["hf"],
                          "chatter_ratio": float(max(fx["chatter"])),
                          "chatter_ratio_by_frequency": fx["chatter"],
                          "M_by_frequency": fx["M"], "command_peak": fx["u_peak"],
                          "reference_offset": centre, "reference_amplitude": ref_amp,
                          "bandwidth_hz_nominal_command": bws[("fixed", "nominal")]["bandwidth_hz"]}
    out["gain_only"] = {"M": float(np.mean(go["M"])), "L": float(np.mean(go["L"])),
                        "residual_lag_deg": go["lag"], "M_by_frequency": go["M"],
                        "hf_ratio": float(max(go["hf"])),
                        "chatter_ratio": float(max(go["chatter"])),
                        "bandwidth_hz": bws[("gain_only", "limit")]["bandwidth_hz"],
                        "bandwidth_hz_nominal_command":
                            bws[("gain_only", "nominal")]["bandwidth_hz"]}
    out["bandwidth_ratio"] = b["bandwidth_hz"] / bw_ol
    out["bandwidth_ratio_nominal"] = bws[("fixed", "nominal")]["bandwidth_hz"] / bw_ol
    out["command_headroom"] = cmd / a0
    out["bandwidth_frequencies_hz"] = bw_f.tolist()
    out["bandwidth_curves"] = {k: [float(v) for v in g] for k, g in curves.items()}
    out["config"] = cfg.to_ros_params("controller")["controller"]["ros__parameters"]
    out["design_notes"] = jsonable(cfg.notes)
    if keep_traces:
        out["_traces"] = traces
        out["_config"] = cfg
    return out


# ---------------------------------------------------------------------------
# PZT
# ---------------------------------------------------------------------------
def _piezo_cases(amps: Sequence[float], out_amp: Any, scale: float, plan: ExperimentPlan,
                 fs: float) -> list[dict[str, Any]]:
    """The PZT test cases: Fig. 18 as stepped plateaus, then the paper's Fig. 22 points.

    Each: the reference ``r``, the exact input amplitude ``a`` at each sample,
    which loops count (``keep``), and what to report (``info``).
    """
    from ..core.signals import fig18_plateaus, sine

    f_lo, f_hi = (float(v) for v in plan.fig18_hz)
    cases = []
    # Fig. 18 as stepped plateaus: decreasing amplitude, increasing frequency
    pa = list(amps[::-1])
    pf = list(np.geomspace(f_lo, f_hi, len(pa)))
    _, r, plats = fig18_plateaus([float(out_amp(a)) for a in pa], pf, plan.fig18_periods, fs_hz=fs)
    a_exact = np.empty_like(r)
    bounds = [p.start for p in plats] + [len(r)]
    a_exact[:bounds[0]] = pa[0]
    for j, p in enumerate(plats):  # each plateau and the transition after it
        a_exact[p.start:bounds[j + 1]] = pa[j + 1] if j + 1 < len(pa) else pa[j]
        a_exact[p.start:p.stop] = pa[j]
    segs = [(p.start, p.stop) for p in plats]
    cases.append(dict(name="fig18_plateaus", r=r, a=a_exact, first=plats[0].start,
                      keep=lambda lp, segs=segs: any(lp.start >= s0 and lp.end <= s1 - 1
                                                     for s0, s1 in segs),
                      info={"amplitudes": pa, "frequencies_hz": [p.frequency_hz for p in plats],
                            "periods_per_plateau": plan.fig18_periods}))
    for ap, fp in PAPER_POINTS:
        a = ap * scale
        _, r = sine(float(out_amp(a)), fp, plan.piezo_point_periods / fp, fs)
        cases.append(dict(name=f"A={ap:g} ({a:g} peak), {fp:g} Hz", r=r, a=np.full_like(r, a),
                          keep=_after_first_loop(fs / fp),
                          info={"paper_amplitude": ap, "amplitude": a, "frequency_hz": fp}))

    return cases


def _piezo_continuous(plant: Any, cfg: Any, a_range: tuple[float, float], lag_of: Any,
                      angle_of_sched: Any, plan: ExperimentPlan, fs: float) -> dict[str, Any]:
    """The continuously decaying Fig. 18 signal (reported apart from the cases): M of each
    mode and of the ideal variable phaser driven by the exact envelope."""
    from ..core.control import simulate_closed_loop
    from ..core.design import make_controller
    from ..core.phasers import IdealPhaser
    from ..core.signals import fig18_continuous

    f_lo, f_hi = (float(v) for v in plan.fig18_hz)
    sched_in_output = cfg.magnitude_source == "reference"
    a_start, a_end = a_range
    t, r = fig18_continuous(a_start, a_end, f_lo, f_hi, plan.continuous_s, fs)
    env = a_start * np.exp(math.log(a_end / a_start) / plan.continuous_s
                           * np.minimum(t, plan.continuous_s))
    p0 = fs / f_lo
    keep = lambda lp: lp.start >= 0.5 * p0  # noqa: E731 - all loops after the initial rise
    cont: dict[str, Any] = {"amplitude_range": [a_start, a_end], "frequency_hz": [f_lo, f_hi],
                            "duration_s": plan.continuous_s}
    cont["M_reference_floor"], _, cont["n_loops"] = _mean_loops(r, r, fs, keep)
    for label, kw in (("gain_only", dict(mode="gain_only")), ("fixed", dict(mode="fixed")),
                      ("variable_loop", dict(mode="variable", magnitude_estimator="loop")),
                      ("variable_instantaneous",
                       dict(mode="variable", magnitude_estimator="instantaneous"))):
        res = simulate_closed_loop(make_controller(cfg, **kw), plant, r)
        cont[f"M_{label}"] = _mean_loops(r, res["y"], fs, keep)[0]
    # ideal: the exact amplitude of the envelope at every sample
    a_env = env if sched_in_output else None
    theta = angle_of_sched(env) if sched_in_output else lag_of(env)
    ff = cfg.feedforward_gain * IdealPhaser(0.0).apply_variable(r, theta)
    res = simulate_closed_loop(make_controller(cfg, mode="variable",
                                               magnitude_estimator="instantaneous"),
                               plant, r, feedforward=ff,
                               magnitude=a_env if a_env is not None else env)
    cont["M_ideal"] = _mean_loops(r, res["y"], fs, keep)[0]
    cont["M_variable"] = cont[f"M_variable_{cfg.magnitude_estimator}"]
    return cont


def piezo_experiment(plan: ExperimentPlan = FULL, keep_traces: bool = False) -> dict[str, Any]:
    """Run the PZT experiment (Sec. VIII-B); return the ``piezo`` result dictionary."""
    from scipy.interpolate import PchipInterpolator

    from ..core.control import simulate_closed_loop
    from ..core.design import make_controller
    from ..core.phasers import IdealPhaser
    from ..core.transducer import PRESETS, make_transducer

    info = PRESETS["piezo"]
    fs = float(info.fs_hz)
    plant = make_transducer("piezo")
    amps_all = tuple(float(a) for a in info.amplitudes)
    amps = amps_all if plan.piezo_amplitudes is None else tuple(
        amps_all[i] for i in plan.piezo_amplitudes)
    a0 = float(info.nominal_amplitude)
    cmd = float(info.command_limit)
    resp, cfg = design_for("piezo", plan)
    q = cfg.notes["quasistatic_hz"]
    t_amps = np.asarray(cfg.notes["identified_amplitudes"])
    t_lags = np.asarray(cfg.notes["identified_lag_deg"])
    gains = inband_gains(resp, q)
    out_amp = PchipInterpolator(t_amps, gains * t_amps)  # input amplitude -> output amplitude
    lag_of = PchipInterpolator(t_amps, t_lags)  # input amplitude -> lag (deg)
    # schedule of the ideal/oracle in the table's own units
    sched_in_output = cfg.magnitude_source == "reference"
    angle_of_sched = PchipInterpolator(np.asarray(cfg.table_amplitudes),
                                       np.asarray(cfg.table_angles_deg))
    out: dict[str, Any] = {
        "lag_by_amplitude": [{"amplitude": float(a), "lag_deg": float(v)}
                             for a, v in zip(t_amps, t_lags)],
        "nominal_amplitude": a0,
        "fixed_angle_deg": cfg.angle_deg,
        "command_limit": cmd,
    }
    scale = amps_all[-1] / PAPER_RANGE_TOP

    cases = _piezo_cases(amps, out_amp, scale, plan, fs)

    def run_case(case):
        r, a_ex, keep = case["r"], case["a"], case["keep"]
        row: dict[str, Any] = {"name": case["name"], **case["info"]}
        runs = {}
        for label, kw in (("gain_only", dict(mode="gain_only")), ("fixed", dict(mode="fixed")),
                          ("variable_loop", dict(mode="variable", magnitude_estimator="loop")),
                          ("variable_instantaneous",
                           dict(mode="variable", magnitude_estimator="instantaneous"))):
            res = simulate_closed_loop(make_controller(cfg, **kw), plant, r)
            m, l_, row["n_loops"] = _mean_loops(r, res["y"], fs, keep)
            row[f"M_{label}"], row[f"L_{label}"] = m, l_
            runs[label] = res["y"]
        theta = lag_of(a_ex)
        ff = cfg.feedforward_gain * IdealPhaser(0.0).apply_variable(r, theta)
        sched = out_amp(a_ex) if sched_in_output else a_ex
        res = simulate_closed_loop(make_controller(cfg, mode="variable",
                                                   magnitude_estimator="instantaneous"),
                                   plant, r, feedforward=ff, magnitude=sched)
        row["M_ideal"], row["L_ideal"], _ = _mean_loops(r, res["y"], fs, keep)
        runs["ideal"] = res["y"]
        return row, runs

    rows, case_traces = [], {}
    for case in cases:
        row, runs = run_case(case)
        rows.append(row)
        case_traces[case["name"]] = (case["r"], runs, case.get("first", 0))
    # estimator comparison -> M_variable is the better one (the design default)
    mean_loop = float(np.mean([rw["M_variable_loop"] for rw in rows]))
    mean_inst = float(np.mean([rw["M_variable_instantaneous"] for rw in rows]))
    better = "loop" if mean_loop <= mean_inst else "instantaneous"
    for rw in rows:
        rw["M_variable"] = rw[f"M_variable_{cfg.magnitude_estimator}"]
    out["estimators"] = {"mean_M_loop": mean_loop, "mean_M_instantaneous": mean_inst,
                         "better": better, "default": cfg.magnitude_estimator}
    out["cases"] = [{k: jsonable(v) for k, v in rw.items()} for rw in rows]

    out["continuous"] = _piezo_continuous(plant, cfg, (float(out_amp(amps[-1])),
                                                       float(out_amp(amps[0]))),
                                          lag_of, angle_of_sched, plan, fs)
    out["config"] = cfg.to_ros_params("controller")["controller"]["ros__parameters"]
    out["design_notes"] = jsonable(cfg.notes)
    if keep_traces:
        out["_traces"] = case_traces
        out["_config"] = cfg
    return out


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------
def acceptance(results: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """The acceptance checks of the reproduction: ``(check, passed, figures)``."""
    checks: list[tuple[str, bool, str]] = []
    s = results.get("sma")
    if s:
        lag = s["identified_lag_deg"]
        checks.append(("SMA identified lag 38 +/- 1 deg", abs(lag - 38.0) <= 1.0, f"{lag:.2f} deg"))
        mo, mc = s["open_loop"]["M_by_frequency"], s["closed_loop"]["M_by_frequency"]
        ratios = [c / o for c, o in zip(mc, mo)]
        checks.append(("SMA closed-loop M <= 0.05 x open-loop M (each test frequency)",
                       all(x <= 0.05 for x in ratios), ", ".join(f"{x:.3f}" for x in ratios)))
        rl = s["closed_loop"]["residual_lag_deg"]
        checks.append(("SMA residual lag <= 1.5 deg at each test frequency",
                       all(abs(x) <= 1.5 for x in rl), ", ".join(f"{x:.2f}" for x in rl)))
        hf = s["closed_loop"]["hf_ratio"]
        checks.append(("SMA hf_ratio <= 0.02 (all command content above 5 f)", hf <= 0.02,
                       f"{hf:.3f} (gain_only {s['gain_only']['hf_ratio']:.3f}: harmonics of the "
                       "hysteresis inverse)"))
        ch = s["closed_loop"]["chatter_ratio"]
        checks.append(("SMA no limit cycle: chatter_ratio (non-harmonic, above 5 f) <= 0.02",
                       ch <= 0.02, f"{ch:.2e}"))
        mg = s["gain_only"]["M_by_frequency"]
        rr = [g / c for g, c in zip(mg, mc)]
        checks.append(("SMA phaser M <= gain_only M / 1.5 (same loop gain, each frequency)",
                       all(x >= 1.5 for x in rr), "gain_only/phaser = " + ", ".join(
                           f"{x:.2f}" for x in rr)))
        br = s["bandwidth_ratio"]
        checks.append((f"SMA bandwidth ratio >= 10 (command limit {s['command_limit']:g} = "
                       f"{s['command_headroom']:g}x nominal)", br >= 10.0,
                       f"{br:.1f} (nominal-limited {s['bandwidth_ratio_nominal']:.1f})"))
    p = results.get("piezo")
    if p:
        cs = p["cases"]
        # variable <= fixed within 2 %: at the nominal amplitude (the paper's A=1, 1 Hz
        # point) both phasers have the same angle, and a strong loop leaves their
        # difference to the variable phaser's scheduling noise
        order = [c["M_variable"] <= 1.02 * c["M_fixed"] and c["M_fixed"] < c["M_gain_only"]
                 for c in cs]
        checks.append(("PZT M_variable <= M_fixed (2 %) < M_gain_only in every case", all(order),
                       "; ".join(f"{c['M_variable']:.4g} <= {c['M_fixed']:.4g} < "
                                 f"{c['M_gain_only']:.4g}" for c in cs)))
        mv = float(np.mean([c["M_variable"] for c in cs]))
        mf = float(np.mean([c["M_fixed"] for c in cs]))
        checks.append(("PZT mean M_variable <= 0.7 x mean M_fixed", mv <= 0.7 * mf,
                       f"ratio {mv / mf:.3f}"))
        ri = [c["M_variable"] / c["M_ideal"] for c in cs]
        checks.append(("PZT every M_variable <= 1.15 x M_ideal", all(x <= 1.15 for x in ri),
                       ", ".join(f"{x:.3f}" for x in ri)))
    return checks


def format_table(results: dict[str, Any]) -> str:
    """A readable report of the results (and the acceptance checks)."""
    lines: list[str] = []
    s = results.get("sma")
    if s:
        ol, cl, go = s["open_loop"], s["closed_loop"], s["gain_only"]
        lines.append("SMA actuator (Sec. VIII-A): fixed lead phaser in closed loop")
        lines.append(f"  identified quasistatic lag {s['identified_lag_deg']:.2f} deg; design: "
                     + _design_line(s))
        lines.append(f"  {'':22s}" + "".join(f"{f:>12g} Hz" for f in s["test_frequencies_hz"]))
        lines.append(f"  {'M open loop (u,y)':22s}" + _row(ol["M_by_frequency"], 15, ".4f"))
        lines.append(f"  {'M closed, phaser':22s}" + _row(cl["M_by_frequency"], 15, ".4f"))
        lines.append(f"  {'M closed, gain_only':22s}" + _row(go["M_by_frequency"], 15, ".4f"))
        lines.append(f"  {'lag open (deg)':22s}" + _row(ol["lag_deg_by_frequency"], 15, ".2f"))
        lines.append(f"  {'lag closed, phaser':22s}" + _row(cl["residual_lag_deg"], 15, ".2f"))
        lines.append(f"  {'lag closed, gain_only':22s}" + _row(go["residual_lag_deg"], 15, ".2f"))
        lines.append(f"  {'hf_ratio (phaser)':22s}" + _row(cl["hf_ratio_by_frequency"], 15, ".3f"))
        lines.append(f"  {'chatter_ratio (phaser)':22s}"
                     + _row(cl["chatter_ratio_by_frequency"], 15, ".1e"))
        lines.append(f"  {'command peak (phaser)':22s}" + _row(cl["command_peak"], 15, ".2f"))
        lines.append(f"  bandwidth (-3 dB): open loop {ol['bandwidth_hz']:.2f} Hz; closed, phaser "
                     f"{cl['bandwidth_hz']:.2f} Hz (peak gain {cl['peak_gain']:.2f}, command "
                     f"{cl['command_peak_at_bandwidth']:.1f} of {s['command_limit']:g} there; "
                     f"unsaturated command up to {cl['unsaturated_bandwidth_hz']:.2f} Hz), "
                     f"gain_only {go['bandwidth_hz']:.2f} Hz")
        lines.append(f"  bandwidth ratio {s['bandwidth_ratio']:.1f} with the command limit "
                     f"{s['command_limit']:g} ({s['command_headroom']:g}x the nominal amplitude; "
                     f"at 10x the open-loop bandwidth the command peaks at "
                     f"{cl['command_peak_at_10x_open_loop_bandwidth']:.1f}); "
                     f"{s['bandwidth_ratio_nominal']:.1f} with the command limited to "
                     f"{s['nominal_command_limit']:g}")
        lines.append("")
    p = results.get("piezo")
    if p:
        lines.append("PZT bimorph (Sec. VIII-B): one loop, four phasers")
        lines.append("  phi(A): " + ", ".join(f"{e['amplitude']:g}: {e['lag_deg']:.2f}"
                                              for e in p["lag_by_amplitude"])
                     + f" deg; fixed angle {p['fixed_angle_deg']:.2f} deg; design: "
                     + _design_line(p))
        hdr = ["gain_only", "fixed", "var loop", "var inst", "ideal", "var/ideal"]
        lines.append(f"  {'case (M, output units)':34s}" + "".join(f"{h:>11s}" for h in hdr))
        for c in p["cases"]:
            vals = [c["M_gain_only"], c["M_fixed"], c["M_variable_loop"],
                    c["M_variable_instantaneous"], c["M_ideal"]]
            lines.append(f"  {c['name'][:34]:34s}" + "".join(f"{v:11.4f}" for v in vals)
                         + f"{c['M_variable'] / c['M_ideal']:11.3f}")
        c = p["continuous"]
        vals = [c["M_gain_only"], c["M_fixed"], c["M_variable_loop"], c["M_variable_instantaneous"],
                c["M_ideal"]]
        lines.append(f"  {'continuous decay (apart)':34s}" + "".join(f"{v:11.4f}" for v in vals)
                     + f"   floor (M of r vs r) {c['M_reference_floor']:.4f}")
        e = p["estimators"]
        lines.append(f"  magnitude estimators: mean M loop {e['mean_M_loop']:.4f}, instantaneous "
                     f"{e['mean_M_instantaneous']:.4f} -> better: {e['better']} "
                     f"(default {e['default']})")
        lines.append("")
    checks = acceptance(results)
    if checks:
        lines.append("Acceptance")
        for name, ok, figures in checks:
            lines.append(f"  [{'PASS' if ok else 'FAIL'}] {name}: {figures}")
    if "runtime_s" in results:
        lines.append(f"runtime {results['runtime_s']:.1f} s")
    return "\n".join(lines)


def _row(values: Sequence[float], width: int, fmt: str) -> str:
    return "".join(f"{v:{width}{fmt}}" for v in values)


def _design_line(part: dict[str, Any]) -> str:
    c, n = part["config"], part["design_notes"]
    return (f"{c['mode']} {n['implementation']} order {c['order']} over {c['band_hz'][0]:g}-"
            f"{c['band_hz'][1]:g} Hz, K {c['loop_gain']:.3g}, {n['structure']}, kff "
            f"{c['feedforward_gain']:.3g}; margins GM {n['gain_margin_db']:.1f} dB PM "
            f"{n['phase_margin_deg']:.0f} deg (worst case), |1+L| >= "
            f"{n['min_return_difference_in_operating_range']:.1f} in the operating range")


# ---------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------
def make_plots(results: dict[str, Any], directory: str) -> list[str]:
    """Write the figures (PNG, matplotlib Agg) into ``directory``; return their paths.

    Needs results produced with ``keep_traces=True`` for the loop figures.
    """
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(directory, exist_ok=True)
    paths = []
    s, p = results.get("sma"), results.get("piezo")
    if s and "_traces" in s:
        paths += _plot_sma(plt, s, directory)
    if p and "_traces" in p:
        paths += _plot_piezo_loops(plt, p, directory)
    paths.append(_plot_phasers_bode(plt, s, p, directory))
    paths.append(_plot_phi_of_a(plt, p, directory))
    return paths


def _plot_sma(plt, s: dict[str, Any], directory: str) -> list[str]:
    """SMA loops (open and closed) per test frequency, and the bandwidth curves."""
    paths = []
    tr = s["_traces"]
    fig, axes = plt.subplots(1, len(s["test_frequencies_hz"]), figsize=(11, 4.5), squeeze=False)
    for ax, f in zip(axes[0], s["test_frequencies_hz"]):
        u, y = tr[f"open_{f:g}"]
        ax.plot(u, y, lw=0.8, label="open loop (u, y)")
        for mode, st in (("gain_only", "--"), ("fixed", "-")):
            r, yc, _ = tr[f"{mode}_{f:g}"]
            ax.plot(r, yc, st, lw=0.8, label=f"closed, {'phaser' if mode == 'fixed' else mode}"
                    " (r, y)")
        ax.set_title(f"SMA, {f:g} Hz")
        ax.set_xlabel("u (input units) / r (output units)")
        ax.set_ylabel("y (output units)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    paths.append(_save(fig, directory, "sma_loops.png"))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    bf = s["bandwidth_frequencies_hz"]
    for k, g in s["bandwidth_curves"].items():
        ax.loglog(bf, np.asarray(g) / g[0], lw=1, label=k)
    ax.axhline(1 / math.sqrt(2), color="k", lw=0.5)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("first-harmonic gain / low-frequency gain")
    ax.set_title("SMA bandwidth")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    paths.append(_save(fig, directory, "sma_bandwidth.png"))
    return paths


def _plot_piezo_loops(plt, p: dict[str, Any], directory: str) -> list[str]:
    """PZT loops and error loops of the first case, per mode."""
    paths = []
    name = p["cases"][0]["name"]
    r, runs, k0 = p["_traces"][name]
    r = r[k0:]
    runs = {k: v[k0:] for k, v in runs.items()}
    fig, axes = plt.subplots(1, 5, figsize=(17, 4), sharey=True)
    for ax, label in zip(axes, ("gain_only", "fixed", "variable_loop",
                                "variable_instantaneous", "ideal")):
        ax.plot(r, runs[label], lw=0.6)
        ax.set_title(f"PZT {name}: {label}", fontsize=9)
        ax.set_xlabel("r (output units)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y (output units)")
    fig.tight_layout()
    paths.append(_save(fig, directory, "piezo_loops.png"))
    fig, axes = plt.subplots(1, 5, figsize=(17, 4), sharey=True)
    for ax, label in zip(axes, ("gain_only", "fixed", "variable_loop",
                                "variable_instantaneous", "ideal")):
        ax.plot(r, runs[label] - r, lw=0.6)
        ax.set_title(f"error loop y - r: {label}", fontsize=9)
        ax.set_xlabel("r (output units)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("y - r (output units)")
    fig.tight_layout()
    paths.append(_save(fig, directory, "piezo_error_loops.png"))
    return paths


def _plot_phasers_bode(plt, s: dict[str, Any] | None, p: dict[str, Any] | None,
                       directory: str) -> str:
    """Bode plot of each designed phaser."""
    from ..core.design import make_phaser
    from ..core.phasers import HilbertPhaser, PDPhaser

    fig, (axm, axp) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for part, label in ((s, "SMA"), (p, "PZT")):
        if not part or "_config" not in part:
            continue
        cfg = part["_config"]
        fs = cfg.rate_hz
        f = np.geomspace(cfg.band_hz[0] / 30, 0.45 * fs, 600)
        curves = [(f"{label} fixed lead {cfg.angle_deg:.1f} deg",
                   make_phaser(cfg, "fixed").frequency_response(f))]
        if len(cfg.table_amplitudes) > 1 and label == "PZT":
            vp = make_phaser(cfg, "variable")
            for a in (cfg.table_amplitudes[0], cfg.table_amplitudes[-1]):
                curves.append((f"{label} variable at |m|={a:.2f}", vp.frequency_response(f, a)))
            fc = math.sqrt(cfg.band_hz[0] * cfg.band_hz[1])
            curves.append((f"{label} PD {cfg.angle_deg:.1f} deg at {fc:g} Hz",
                           PDPhaser(cfg.angle_deg, fc, fs).frequency_response(f)))
            hp = HilbertPhaser(cfg.angle_deg, fs, band_hz=(max(cfg.band_hz[0], 1.0),
                                                           cfg.band_hz[1]))
            curves.append((f"{label} FIR Hilbert {cfg.angle_deg:.1f} deg (delay removed)",
                           hp.frequency_response(f, remove_delay=True)))
        for text, h in curves:
            axm.semilogx(f, 20 * np.log10(np.abs(h)), lw=1, label=text)
            axp.semilogx(f, np.degrees(np.angle(h)), lw=1, label=text)
    axm.set_ylabel("gain (dB)")
    axp.set_ylabel("phase (deg)")
    axp.set_xlabel("frequency (Hz)")
    axp.set_ylim(-30, 70)
    axm.legend(fontsize=7)
    for ax in (axm, axp):
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return _save(fig, directory, "phasers_bode.png")


def _plot_phi_of_a(plt, p: dict[str, Any] | None, directory: str) -> str:
    """Identified lag against amplitude, with the phasers' angles (Fig. 20)."""
    from ..core.design import make_phaser

    fig, ax = plt.subplots(figsize=(6, 4))
    if p:
        a = [e["amplitude"] for e in p["lag_by_amplitude"]]
        v = [e["lag_deg"] for e in p["lag_by_amplitude"]]
        ax.plot(a, v, "o", label="PZT identified lag")
        if "_config" in p:
            cfg = p["_config"]
            vp = make_phaser(cfg, "variable")
            m = np.linspace(cfg.table_amplitudes[0], cfg.table_amplitudes[-1], 200)
            # table abscissa is in the scheduling signal's units; map back to input amplitude
            ain = np.interp(m, cfg.table_amplitudes, a)
            ax.plot(ain, [vp.angle_at(x) for x in m], "-", lw=1, label="variable phaser angle")
            ax.axhline(cfg.angle_deg, ls="--", lw=1, label="fixed phaser angle")
    ax.set_xlabel("input amplitude A (peak, input units)")
    ax.set_ylabel("phi(A) (deg)")
    ax.set_title("Lag versus amplitude (Fig. 20)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, directory, "phi_of_A.png")


def _save(fig, directory: str, name: str) -> str:
    import os

    import matplotlib.pyplot as plt

    path = os.path.join(directory, name)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------
# entry points
# ---------------------------------------------------------------------------
def run(plan: ExperimentPlan = FULL, experiments: Sequence[str] = ("sma", "piezo"),
        keep_traces: bool = False) -> dict[str, Any]:
    """Run the experiments; return ``{'sma': ..., 'piezo': ..., 'runtime_s': ...}``."""
    unknown = set(experiments) - {"sma", "piezo"}
    if unknown:
        raise ValueError(f"unknown experiment(s) {sorted(unknown)}; choose 'sma' and/or 'piezo'")
    t0 = time.perf_counter()
    results: dict[str, Any] = {}
    if "sma" in experiments:
        results["sma"] = sma_experiment(plan, keep_traces)
    if "piezo" in experiments:
        results["piezo"] = piezo_experiment(plan, keep_traces)
    results["runtime_s"] = time.perf_counter() - t0
    return results


def _public(results: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in results.items():
        out[k] = {kk: vv for kk, vv in v.items() if not kk.startswith("_")} if isinstance(
            v, dict) else v
    out["acceptance"] = [{"check": n, "passed": ok, "figures": f} for n, ok, f in
                         acceptance(results)]
    return jsonable(out)


def main(argv: list[str] | None = None) -> int:
    """``phaser-ros reproduce [--json FILE] [--plots DIR] [--quick] [--only sma|piezo]``."""
    parser = argparse.ArgumentParser(
        prog="phaser-ros reproduce",
        description="Run the paper's SMA and PZT experiments offline on the simulated "
                    "transducers and print the results table.")
    parser.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    parser.add_argument("--plots", metavar="DIR", help="write the figures (PNG) into DIR")
    parser.add_argument("--quick", action="store_true",
                        help="reduced plan (seconds; for smoke tests, not the paper's numbers)")
    parser.add_argument("--only", choices=("sma", "piezo"), help="run one experiment only")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    plan = QUICK if args.quick else FULL
    exps = (args.only,) if args.only else ("sma", "piezo")
    results = run(plan, exps, keep_traces=bool(args.plots))
    print(format_table(results))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(_public(results), fh, indent=2)
        print(f"wrote {args.json}")
    if args.plots:
        for path in make_plots(results, args.plots):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
