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
import os
import sys
import time
from dataclasses import dataclass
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

    The margin-limited loop: the design procedure's strongest loop under GM
    6 dB / PM 45 deg / Ms 2.  SMA: fixed phaser (the paper's SMA experiment),
    operating range the test frequencies.  PZT: the variable phaser (the
    paper's PZT experiment), operating range the Fig. 18 plateau frequencies
    and the test frequencies, the paper's loop structure (PI + roll-off, no
    notch or lag compensator).
    """
    resp, loop = stepped_sine_preset(preset, plan)
    return resp, _margin_limited(preset, resp, loop, plan)


def _margin_limited(preset: str, resp: Any, loop: Any, plan: ExperimentPlan) -> Any:
    from ..core.design import design_controller
    from ..core.transducer import PRESETS

    info = PRESETS[preset]
    tests = tuple(float(f) for f in info.test_frequencies_hz)
    if preset == "sma":
        return design_controller(resp, info, loop_responses=[loop],
                                 operating_hz=(min(tests), max(tests)), mode="fixed")
    f_lo, f_hi = (float(v) for v in plan.fig18_hz)
    op = (min(f_lo, min(tests)), max(f_hi, max(tests)))
    return design_controller(resp, info, loop_responses=[loop], operating_hz=op,
                             mode="variable", elements=("rolloff",))


#: the loops each experiment runs, in the order they are reported
LOOPS = ("paper", "margin_limited")
LOOP_TITLES = {
    "paper": "the paper's loop (Sec. VIII-C): phaser in tandem, proportional gain only",
    "margin_limited": "the margin-limited loop: the design procedure's strongest loop",
}
#: the order of the SMA phaser in the paper's loop ("a fourth-order linear approximation")
PAPER_SMA_ORDER = 4


def paper_loop(preset: str, response: Any, loop_response: Any, designed: Any) -> Any:
    """The paper's loop: ``u = sat(K Φ[kff r + (r - y)])`` with the designed phaser.

    Sec. VIII-C: the results "were obtained without any tuning other than the
    selection of a loop gain": steps 1-3 as the design procedure does them
    (the lags, the operational band, the lead phaser and the feed-forward of
    ``designed``), then step 4, the loop gain "as high as the control
    authority and the phase margin allow" -- a proportional gain, no
    integral action, no roll-off, notch or lag compensator.  ``K`` is the
    smaller of the command-authority gain
    (:func:`~phaser_ros.core.design.command_authority`) and the largest gain
    meeting the same requirements as the margin-limited loop (GM 6 dB, PM
    45 deg, Ms 2) on every identified row (and the resonance moved +-10 %)
    with every phaser the experiment runs in that loop.  The SMA's phaser is
    of order 4, the paper's.

    Parameters
    ----------
    preset : {'sma', 'piezo'}
    response, loop_response : FrequencyResponse
        :func:`stepped_sine_preset`'s identification and margin run.
    designed : ControllerConfig
        The margin-limited design (:func:`design_for`); its phaser, band,
        feed-forward and limits are kept.

    Returns
    -------
    ControllerConfig
        ``notes`` updated: ``structure``, ``loop_gain_limited_by``,
        ``command_authority_gain``, the worst margins and
        ``min_return_difference_in_operating_range``.
    """
    from ..core import loop_design as ld
    from ..core.design import command_authority, phaser_responses

    cfg = designed.replace(integral_hz=0.0, rolloff_hz=0.0, notch_hz=0.0, lag_hz=0.0,
                           integral_leak_hz=0.0)
    if preset == "sma":
        cfg = cfg.replace(order=PAPER_SMA_ORDER)
    fs = float(cfg.rate_hz)
    req = ld.Requirements()
    band = (float(cfg.band_hz[0]), float(cfg.band_hz[1]))
    f_lo, f_hi = (float(v) for v in cfg.notes["operating_hz"])
    grid = np.geomspace(min(band[0], f_lo) / 3.0, 0.499 * fs, 500)
    rows, _ = ld.margin_rows([response, loop_response], grid)
    delay = ld.loop_delay(grid, fs, req.extra_delay_s)
    plant_loops = [row * delay for row in rows]
    res = ld.resonance([max(rows, key=lambda r: float(np.max(np.abs(r))))], grid)
    if res is not None:
        plant_loops += [r * delay for r in ld.drifted_rows(rows, grid, 0.3 * res[0])]
    lags = np.asarray(cfg.table_angles_deg, dtype=float)
    used = ("gain_only", "fixed", "variable") if preset == "piezo" else ("gain_only", "fixed")
    op = (grid >= f_lo * (1 - 1e-9)) & (grid <= f_hi * (1 + 1e-9))
    phs, peak, nominal = [], 0.0, None
    for pm in used:
        p_rows, nom = phaser_responses("lead", pm, lags, cfg.angle_deg, band, cfg.order, fs,
                                       grid)
        phs += p_rows
        peak = max(peak, float(np.max(np.abs(nom[op]))))
        if pm == ("variable" if preset == "piezo" else "fixed"):
            nominal = nom
    a_ref = float(cfg.notes["inband_gain"]) * float(cfg.notes.get(
        "nominal_amplitude", _preset_nominal(preset)))
    k_auth = command_authority(cfg.feedforward_gain, a_ref, peak,
                               (cfg.command_min, cfg.command_max))
    check = ld.MarginCheck([ph * row for ph in phs for row in plant_loops], grid, req)
    k, limit = ld.largest_gain(check, k_auth)
    if not k > 0:
        raise ValueError(f"no proportional gain meets the margins for the {preset} paper loop")
    mg = check.margins(k)
    i_nom = int(np.argmin([abs(math.log(a / _preset_nominal(preset))) if a > 0 else math.inf
                           for a in ld.margin_rows([response, loop_response], grid)[1]]))
    score = float(np.min(np.abs(1.0 + k * nominal[op] * plant_loops[i_nom][op])))
    notes = dict(cfg.notes)
    notes.update({
        "structure": "P (no integral, no roll-off)",
        "loop_gain_limited_by": limit,
        "command_authority_gain": k_auth,
        "gain_margin_db": 20 * math.log10(mg["gain_margin"]) if math.isfinite(
            mg["gain_margin"]) else math.inf,
        "phase_margin_deg": mg["phase_margin_deg"],
        "crossover_hz": mg["crossover_hz"],
        "sensitivity_peak": mg["sensitivity_peak"],
        "min_return_difference_in_operating_range": score,
    })
    return cfg.replace(loop_gain=float(k), notes=notes)


def _preset_nominal(preset: str) -> float:
    from ..core.transducer import PRESETS

    return float(PRESETS[preset].nominal_amplitude)


def designs_for(preset: str, plan: ExperimentPlan = FULL) -> tuple[Any, dict[str, Any]]:
    """One identification, both loops: ``(response, {'paper': cfg, 'margin_limited': cfg})``."""
    resp, loop = stepped_sine_preset(preset, plan)
    strong = _margin_limited(preset, resp, loop, plan)
    return resp, {"paper": paper_loop(preset, resp, loop, strong), "margin_limited": strong}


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
                    ref_amp: float, cmd: float, nominal_cmd: float, fs: float,
                    g_ol: list | None = None) -> tuple[float, dict, dict[str, list]]:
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

    if g_ol is None:  # the open loop's sweep (the same for every loop: pass it on)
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
    """Run the SMA experiment (Sec. VIII-A) with both loops; return the ``sma`` dictionary.

    Shared: the identified lag, the open loop (M, L, lag, bandwidth).  Per
    loop (``loops[name]`` for each of :data:`LOOPS`): ``closed_loop`` (the
    fixed phaser), ``gain_only`` (the same loop without it), the bandwidth
    ratios, the curves, the configuration and its design notes.
    """
    from ..core.design import make_phaser
    from ..core.transducer import PRESETS, make_transducer

    info = PRESETS["sma"]
    fs = float(info.fs_hz)
    plant = make_transducer("sma")
    a0 = float(info.nominal_amplitude)
    cmd = float(info.command_limit)
    tests = tuple(float(f) for f in info.test_frequencies_hz)
    resp, cfgs = designs_for("sma", plan)
    out: dict[str, Any] = {"identified_lag_deg": cfgs["paper"].notes["lag_at_nominal_deg"],
                           "test_frequencies_hz": list(tests),
                           "nominal_amplitude": a0,
                           "command_limit": cmd,
                           "command_headroom": cmd / a0,
                           "nominal_command_limit": float(info.nominal_command_limit)}
    ol, traces = _sma_open_loop(plant, tests, a0, fs, plan)
    ol_m, ol_l, ol_lag, y_lo, y_hi = (ol[k] for k in ("M", "L", "lag", "y_lo", "y_hi"))
    centre = 0.5 * (max(y_hi) + min(y_lo))
    ref_amp = 0.9 * 0.5 * (min(y_hi) - max(y_lo))
    bw_f = np.geomspace(0.1, 0.45 * fs, plan.sma_bw_points)
    out["open_loop"] = {"M": float(np.mean(ol_m)), "L": float(np.mean(ol_l)),
                        "lag_deg": float(np.mean(ol_lag)), "M_by_frequency": ol_m,
                        "L_by_frequency": ol_l, "lag_deg_by_frequency": ol_lag,
                        "input_amplitude": a0, "output_range": [min(y_lo), max(y_hi)]}
    out["bandwidth_frequencies_hz"] = bw_f.tolist()
    out["loops"] = {}
    g_open = None
    for name in LOOPS:
        cfg = cfgs[name]
        loop_traces: dict[str, Any] = {}
        cl = _sma_closed_loops(plant, cfg, tests, centre, ref_amp, cmd, fs, plan, loop_traces)
        bw_ol, bws, curves = _sma_bandwidths(plant, cfg, bw_f, a0, centre, ref_amp, cmd,
                                             float(info.nominal_command_limit), fs, g_open)
        g_open = curves["open_loop"]
        out["open_loop"]["bandwidth_hz"] = bw_ol
        part = _sma_loop_result(cl, bws, curves, bw_f, bw_ol, cmd, centre, ref_amp)
        part["phaser_gain_by_frequency"] = [float(v) for v in np.abs(
            make_phaser(cfg, "fixed").frequency_response(np.asarray(tests)))]
        part["config"] = cfg.to_ros_params("controller")["controller"]["ros__parameters"]
        part["design_notes"] = jsonable(cfg.notes)
        if keep_traces:
            part["_traces"] = loop_traces
            part["_config"] = cfg
        out["loops"][name] = part
    if keep_traces:
        out["_traces"] = traces
    return out


def _sma_loop_result(cl: dict, bws: dict, curves: dict, bw_f: np.ndarray, bw_ol: float,
                     cmd: float, centre: float, ref_amp: float) -> dict[str, Any]:
    """One loop's SMA figures from its closed-loop runs and bandwidth sweeps."""
    fx, go = cl["fixed"], cl["gain_only"]
    b = bws[("fixed", "limit")]
    part: dict[str, Any] = {}
    part["closed_loop"] = {"M": float(np.mean(fx["M"])), "L": float(np.mean(fx["L"])),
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
                           "bandwidth_hz_nominal_command":
                               bws[("fixed", "nominal")]["bandwidth_hz"]}
    part["gain_only"] = {"M": float(np.mean(go["M"])), "L": float(np.mean(go["L"])),
                         "residual_lag_deg": go["lag"], "M_by_frequency": go["M"],
                         "hf_ratio": float(max(go["hf"])),
                         "chatter_ratio": float(max(go["chatter"])),
                         "bandwidth_hz": bws[("gain_only", "limit")]["bandwidth_hz"],
                         "bandwidth_hz_nominal_command":
                             bws[("gain_only", "nominal")]["bandwidth_hz"]}
    part["bandwidth_ratio"] = b["bandwidth_hz"] / bw_ol
    part["bandwidth_ratio_nominal"] = bws[("fixed", "nominal")]["bandwidth_hz"] / bw_ol
    part["bandwidth_curves"] = {k: [float(v) for v in g] for k, g in curves.items()}
    return part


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
    """Run the PZT experiment (Sec. VIII-B) with both loops; return the ``piezo`` dictionary.

    Shared: the identified phi(A), the fixed angle.  Per loop
    (``loops[name]``): the cases (gain_only, fixed, variable with both
    magnitude estimators, ideal), the continuous decay, the estimator
    comparison, the configuration and its design notes.
    """
    from scipy.interpolate import PchipInterpolator

    from ..core.transducer import PRESETS, make_transducer

    info = PRESETS["piezo"]
    fs = float(info.fs_hz)
    plant = make_transducer("piezo")
    amps_all = tuple(float(a) for a in info.amplitudes)
    amps = amps_all if plan.piezo_amplitudes is None else tuple(
        amps_all[i] for i in plan.piezo_amplitudes)
    resp, cfgs = designs_for("piezo", plan)
    cfg0 = cfgs["margin_limited"]
    q = cfg0.notes["quasistatic_hz"]
    t_amps = np.asarray(cfg0.notes["identified_amplitudes"])
    t_lags = np.asarray(cfg0.notes["identified_lag_deg"])
    gains = inband_gains(resp, q)
    out_amp = PchipInterpolator(t_amps, gains * t_amps)  # input amplitude -> output amplitude
    lag_of = PchipInterpolator(t_amps, t_lags)  # input amplitude -> lag (deg)
    # schedule of the ideal/oracle in the table's own units
    angle_of_sched = PchipInterpolator(np.asarray(cfg0.table_amplitudes),
                                       np.asarray(cfg0.table_angles_deg))
    out: dict[str, Any] = {
        "lag_by_amplitude": [{"amplitude": float(a), "lag_deg": float(v)}
                             for a, v in zip(t_amps, t_lags)],
        "nominal_amplitude": float(info.nominal_amplitude),
        "fixed_angle_deg": cfg0.angle_deg,
        "command_limit": float(info.command_limit),
        "loops": {},
    }
    cases = _piezo_cases(amps, out_amp, amps_all[-1] / PAPER_RANGE_TOP, plan, fs)
    for name in LOOPS:
        cfg = cfgs[name]
        rows, case_traces = [], {}
        for case in cases:
            row, runs = _piezo_case(plant, cfg, case, lag_of, out_amp, fs)
            rows.append(row)
            case_traces[case["name"]] = (case["r"], runs, case.get("first", 0))
        # estimator comparison -> M_variable is the design default's
        mean_loop = float(np.mean([rw["M_variable_loop"] for rw in rows]))
        mean_inst = float(np.mean([rw["M_variable_instantaneous"] for rw in rows]))
        for rw in rows:
            rw["M_variable"] = rw[f"M_variable_{cfg.magnitude_estimator}"]
        part: dict[str, Any] = {
            "estimators": {"mean_M_loop": mean_loop, "mean_M_instantaneous": mean_inst,
                           "better": "loop" if mean_loop <= mean_inst else "instantaneous",
                           "default": cfg.magnitude_estimator},
            "cases": [{k: jsonable(v) for k, v in rw.items()} for rw in rows],
            "continuous": _piezo_continuous(plant, cfg, (float(out_amp(amps[-1])),
                                                         float(out_amp(amps[0]))),
                                            lag_of, angle_of_sched, plan, fs),
            "config": cfg.to_ros_params("controller")["controller"]["ros__parameters"],
            "design_notes": jsonable(cfg.notes),
        }
        if keep_traces:
            part["_traces"] = case_traces
            part["_config"] = cfg
        out["loops"][name] = part
    return out


def _piezo_case(plant: Any, cfg: Any, case: dict[str, Any], lag_of: Any, out_amp: Any,
                fs: float) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """One PZT case in one loop: M and L of each phaser, and the outputs."""
    from ..core.control import simulate_closed_loop
    from ..core.design import make_controller
    from ..core.phasers import IdealPhaser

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
    sched = out_amp(a_ex) if cfg.magnitude_source == "reference" else a_ex
    res = simulate_closed_loop(make_controller(cfg, mode="variable",
                                               magnitude_estimator="instantaneous"),
                               plant, r, feedforward=ff, magnitude=sched)
    row["M_ideal"], row["L_ideal"], _ = _mean_loops(r, res["y"], fs, keep)
    runs["ideal"] = res["y"]
    return row, runs


# ---------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------
#: |closed-loop lag| (deg) that counts as the paper's "almost nothing": a tenth of the 38 deg
ALMOST_ZERO_LAG_DEG = 3.8
#: the paper's test points of the PZT experiment, by case name prefix, as the paper names them
_PZT_CASE_TITLES = (("fig18", "on the Fig. 18 signal (stepped plateaus)"),
                    ("A=1 ", "at (A=1.0, 1 Hz)"), ("A=3 ", "at (A=3.0, 0.5 Hz)"))


@dataclass(frozen=True)
class Check:
    """One acceptance check: ``loop`` (one of :data:`LOOPS`, '' for the identification),
    ``claim`` (True: a claim of the paper, as it states it), the check, the outcome and the
    figures it was decided on."""

    loop: str
    claim: bool
    check: str
    passed: bool
    figures: str


def _case_title(name: str) -> str:
    return next((t for p, t in _PZT_CASE_TITLES if name.startswith(p)), name)


def acceptance(results: dict[str, Any]) -> list[Check]:
    """The checks of the reproduction: the paper's claims per loop, and the loop's health."""
    checks: list[Check] = []
    s = results.get("sma")
    if s:
        lag = s["identified_lag_deg"]
        checks.append(Check("", True, "SMA quasistatic lag 38 deg (+/- 1 deg)",
                            abs(lag - 38.0) <= 1.0, f"{lag:.2f} deg"))
        for name in LOOPS:
            part = s["loops"][name]
            cl, go = part["closed_loop"], part["gain_only"]
            rl = cl["residual_lag_deg"]
            checks.append(Check(name, True, "SMA lag from 38 deg to almost 0 over the operating "
                                f"range (|lag| <= {ALMOST_ZERO_LAG_DEG:g} deg at each test "
                                "frequency)", all(abs(x) <= ALMOST_ZERO_LAG_DEG for x in rl),
                                ", ".join(f"{x:.2f}" for x in rl) + " deg"))
            br = part["bandwidth_ratio"]
            checks.append(Check(name, True, "SMA bandwidth wider by an order of magnitude "
                                f"(ratio >= 10; command limit {s['command_limit']:g} = "
                                f"{s['command_headroom']:g}x nominal)", br >= 10.0,
                                f"{br:.1f} (command limited to the nominal "
                                f"{s['nominal_command_limit']:g}: "
                                f"{part['bandwidth_ratio_nominal']:.1f})"))
            rr = [g / c for g, c in zip(go["M_by_frequency"], cl["M_by_frequency"])]
            checks.append(Check(name, False, "SMA phaser M <= gain_only M / 1.5 (same loop, "
                                "each test frequency)", all(x >= 1.5 for x in rr),
                                "gain_only/phaser " + ", ".join(f"{x:.2f}" for x in rr)))
            ch = cl["chatter_ratio"]
            checks.append(Check(name, False, "SMA no limit cycle (chatter_ratio <= 0.02)",
                                ch <= 0.02, f"{ch:.2e}"))
    p = results.get("piezo")
    if p:
        for name in LOOPS:
            cs = p["loops"][name]["cases"]
            for c in cs:
                mv, mf = c["M_variable"], c["M_fixed"]
                checks.append(Check(name, True, "PZT variable phaser better than fixed "
                                    + _case_title(c["name"]), mv < mf,
                                    f"M {mv:.4g} vs {mf:.4g} (ratio {mv / mf:.3f})"))
            checks.append(Check(name, False, "PZT both phasers better than gain_only in every "
                                "case", all(max(c["M_variable"], c["M_fixed"]) < c["M_gain_only"]
                                            for c in cs),
                                "; ".join(f"{c['M_gain_only']:.4g}" for c in cs)))
            ri = [c["M_variable"] / c["M_ideal"] for c in cs]
            checks.append(Check(name, False, "PZT variable within 15 % of the ideal phaser "
                                "(M_variable <= 1.15 x M_ideal)", all(x <= 1.15 for x in ri),
                                ", ".join(f"{x:.3f}" for x in ri)))
    return checks


def why_failed(results: dict[str, Any]) -> list[str]:
    """For each failed claim of the paper's loop, the figures that bear on it."""
    lines = []
    s = results.get("sma")
    for c in acceptance(results):
        if c.passed or not c.claim or c.loop != "paper":
            continue
        if not (c.check.startswith("SMA lag") and s):
            lines.append(f"paper loop: {c.check} fails: {c.figures}")
            continue
        part = s["loops"]["paper"]
        n, cfg = part["design_notes"], part["config"]
        amps, lags = n["identified_amplitudes"], n["identified_lag_deg"]
        order = np.argsort(amps)
        centre = math.sqrt(cfg["band_hz"][0] * cfg["band_hz"][1])
        ol_lag = s["open_loop"]["lag_deg_by_frequency"]
        for f, lag, g, u, lo in zip(s["test_frequencies_hz"],
                                    part["closed_loop"]["residual_lag_deg"],
                                    part["phaser_gain_by_frequency"],
                                    part["closed_loop"]["command_peak"], ol_lag):
            if abs(lag) <= ALMOST_ZERO_LAG_DEG:
                continue
            lag_u = float(np.interp(u, np.asarray(amps)[order], np.asarray(lags)[order]))
            lines.append(
                f"paper loop, SMA at {f:g} Hz: lag {lag:.1f} deg left. There the order-"
                f"{cfg['order']} lead's gain is {g:.2f} (a constant-phase lead's gain grows as "
                f"f^(theta/90 deg), 1 at the band's centre {centre:.3g} Hz) and the command peaks "
                f"at {u:.2f} (nominal amplitude {s['nominal_amplitude']:g}; the identified "
                f"quasistatic lag at that amplitude: {lag_u:.1f} deg, the fixed phaser "
                f"{cfg['angle_deg']:.1f} deg; open-loop lag at {f:g} Hz: {lo:.1f} deg); the "
                f"proportional gain {cfg['loop_gain']:.3g} ({n['loop_gain_limited_by']}; "
                f"authority {n['command_authority_gain']:.3g}) leaves |1+L| >= "
                f"{n['min_return_difference_in_operating_range']:.2f} to correct the rest.")
        if any(abs(x) > ALMOST_ZERO_LAG_DEG for x in part["closed_loop"]["residual_lag_deg"]):
            lines.append(
                "paper loop, SMA: a proportional loop of that gain leaves the lag the phaser does "
                f"not cancel (the SMA's lag changes with amplitude, {min(lags):.0f}-"
                f"{max(lags):.0f} deg over the identified amplitudes {min(amps):g}-"
                f"{max(amps):g}, and the lead's gain changes the amplitude); the margin-limited "
                "loop's integral action removes it (lag " + ", ".join(
                    f"{x:.2f}" for x in
                    s["loops"]["margin_limited"]["closed_loop"]["residual_lag_deg"]) + " deg).")
    return lines


def format_table(results: dict[str, Any]) -> str:
    """A readable report of the results (and the acceptance checks)."""
    lines: list[str] = []
    s = results.get("sma")
    if s:
        lines += _sma_table(s)
    p = results.get("piezo")
    if p:
        lines += _piezo_table(p)
    checks = acceptance(results)
    if checks:
        lines.append("Acceptance (claim: the paper's, as it states it; check: the loop's health)")
        for c in checks:
            where = f"{c.loop.replace('_', '-')} loop | " if c.loop else "identification | "
            lines.append(f"  [{'PASS' if c.passed else 'FAIL'}] {'claim' if c.claim else 'check'}"
                         f" | {where}{c.check}: {c.figures}")
        for line in why_failed(results):
            lines.append(f"  why: {line}")
    if "runtime_s" in results:
        lines.append(f"runtime {results['runtime_s']:.1f} s")
    return "\n".join(lines)


def _sma_table(s: dict[str, Any]) -> list[str]:
    ol = s["open_loop"]
    fr = s["test_frequencies_hz"]
    lines = ["SMA actuator (Sec. VIII-A): fixed lead phaser in closed loop",
             f"  identified quasistatic lag {s['identified_lag_deg']:.2f} deg; open loop (u, y) "
             f"at the nominal amplitude: M " + ", ".join(f"{v:.4f}" for v in ol["M_by_frequency"])
             + ", lag " + ", ".join(f"{v:.2f}" for v in ol["lag_deg_by_frequency"])
             + f" deg at {', '.join(f'{f:g}' for f in fr)} Hz; bandwidth {ol['bandwidth_hz']:.2f}"
             " Hz"]
    for name in LOOPS:
        lines.append(f"  {name}: {_design_line(s['loops'][name])}")
    short = {"paper": "paper", "margin_limited": "margin-lim."}
    head = "".join(f"{short[name] + ' ' + format(f, 'g') + ' Hz':>22s}" for name in LOOPS
                   for f in fr)
    lines.append(f"  {'(r, y) closed loop':24s}{head}")

    def row(label, get, fmt):
        vals = [v for name in LOOPS for v in get(s["loops"][name])]
        lines.append(f"  {label:24s}" + "".join(f"{v:22{fmt}}" for v in vals))

    row("M, phaser", lambda q: q["closed_loop"]["M_by_frequency"], ".4f")
    row("M, gain_only (same K)", lambda q: q["gain_only"]["M_by_frequency"], ".4f")
    row("M phaser / M open loop", lambda q: [c / o for c, o in zip(
        q["closed_loop"]["M_by_frequency"], ol["M_by_frequency"])], ".3f")
    row("lag, phaser (deg)", lambda q: q["closed_loop"]["residual_lag_deg"], ".2f")
    row("lag, gain_only (deg)", lambda q: q["gain_only"]["residual_lag_deg"], ".2f")
    row("|phaser| at f", lambda q: q["phaser_gain_by_frequency"], ".3f")
    row("hf_ratio, phaser", lambda q: q["closed_loop"]["hf_ratio_by_frequency"], ".3f")
    row("chatter_ratio, phaser", lambda q: q["closed_loop"]["chatter_ratio_by_frequency"], ".1e")
    row("command peak, phaser", lambda q: q["closed_loop"]["command_peak"], ".2f")
    for name in LOOPS:
        q = s["loops"][name]
        cl = q["closed_loop"]
        lines.append(f"  {name}: bandwidth (-3 dB) with the phaser {cl['bandwidth_hz']:.2f} Hz, "
                     f"ratio {q['bandwidth_ratio']:.1f} (command limit {s['command_limit']:g}; "
                     f"peak gain {cl['peak_gain']:.2f}, command {cl['command_peak_at_bandwidth']:.1f}"
                     f" there, unsaturated up to {cl['unsaturated_bandwidth_hz']:.2f} Hz); "
                     f"{q['bandwidth_ratio_nominal']:.1f} with the command limited to "
                     f"{s['nominal_command_limit']:g}; gain_only {q['gain_only']['bandwidth_hz']:.2f}"
                     " Hz")
    lines.append("")
    return lines


def _piezo_table(p: dict[str, Any]) -> list[str]:
    lines = ["PZT bimorph (Sec. VIII-B): one loop, four phasers, twice (the paper's loop and "
             "the margin-limited one)",
             "  phi(A): " + ", ".join(f"{e['amplitude']:g}: {e['lag_deg']:.2f}"
                                      for e in p["lag_by_amplitude"])
             + f" deg; fixed angle {p['fixed_angle_deg']:.2f} deg"]
    hdr = ["gain_only", "fixed", "var loop", "var inst", "ideal", "var/fixed", "var/ideal"]
    for name in LOOPS:
        q = p["loops"][name]
        lines.append(f"  {name}: {_design_line(q)}")
        lines.append(f"  {'case (M, output units)':34s}" + "".join(f"{h:>10s}" for h in hdr))
        for c in q["cases"]:
            vals = [c["M_gain_only"], c["M_fixed"], c["M_variable_loop"],
                    c["M_variable_instantaneous"], c["M_ideal"]]
            lines.append(f"  {c['name'][:34]:34s}" + "".join(f"{v:10.4f}" for v in vals)
                         + f"{c['M_variable'] / c['M_fixed']:10.3f}"
                         + f"{c['M_variable'] / c['M_ideal']:10.3f}")
        c = q["continuous"]
        vals = [c["M_gain_only"], c["M_fixed"], c["M_variable_loop"],
                c["M_variable_instantaneous"], c["M_ideal"]]
        lines.append(f"  {'continuous decay (apart)':34s}" + "".join(f"{v:10.4f}" for v in vals)
                     + f"{c['M_variable'] / c['M_fixed']:10.3f}"
                     + f"   floor (M of r vs r) {c['M_reference_floor']:.4f}")
        e = q["estimators"]
        lines.append(f"  magnitude estimators: mean M loop {e['mean_M_loop']:.4f}, instantaneous "
                     f"{e['mean_M_instantaneous']:.4f} -> better: {e['better']} "
                     f"(default {e['default']})")
    lines.append("")
    return lines


def _row(values: Sequence[float], width: int, fmt: str) -> str:
    return "".join(f"{v:{width}{fmt}}" for v in values)


def _design_line(part: dict[str, Any]) -> str:
    c, n = part["config"], part["design_notes"]
    return (f"{c['mode']} {n['implementation']} order {c['order']} over {c['band_hz'][0]:g}-"
            f"{c['band_hz'][1]:g} Hz, K {c['loop_gain']:.3g} ({n['loop_gain_limited_by']}; "
            f"authority {n['command_authority_gain']:.3g}), {n['structure']}, kff "
            f"{c['feedforward_gain']:.3g}; GM {float(n['gain_margin_db']):.1f} dB, PM "
            + (f"{float(n['phase_margin_deg']):.0f} deg" if math.isfinite(
                float(n["phase_margin_deg"])) else "none (|L| < 1 everywhere)")
            + f" (worst case), |1+L| >= {n['min_return_difference_in_operating_range']:.2f} in "
            "the operating range")


# ---------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------
def make_plots(results: dict[str, Any], directory: str) -> list[str]:
    """Write the figures (PNG, matplotlib Agg) into ``directory``; return their paths.

    Needs results produced with ``keep_traces=True`` for the loop figures:
    ``sma_loops.png`` (open loop, then each loop's error loops with and
    without the phaser, per test frequency), ``sma_bandwidth.png``,
    ``piezo_fig18_<loop>.png`` (each phaser's error loops on the Fig. 18
    plateaus and the error over time), ``piezo_points.png`` (the two test
    points, both loops), ``phasers_bode.png`` and ``phi_of_A.png``.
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
    if p and all("_traces" in p["loops"][n] for n in LOOPS):
        paths += _plot_piezo_loops(p, directory)
    cfgs = {}
    for part, label in ((s, "SMA"), (p, "PZT")):
        if part and "_config" in part["loops"]["margin_limited"]:
            cfgs[label] = {n: part["loops"][n]["_config"] for n in LOOPS}
    paths.append(_plot_phasers_bode(plt, cfgs, directory))
    paths.append(_plot_phi_of_a(plt, p, directory))
    return paths


_PHASER_LABELS = {"fixed": "fixed phaser", "gain_only": "gain_only (no phaser)"}


def _plot_sma(plt, s: dict[str, Any], directory: str) -> list[str]:
    """SMA loops (open loop, each loop's error loops) per test frequency, and the bandwidth."""
    from ..plots import Trace, error_grid, save

    rows = []
    for f, m_open in zip(s["test_frequencies_hz"], s["open_loop"]["M_by_frequency"]):
        u, y = s["_traces"][f"open_{f:g}"]
        trs = [Trace("open loop (u, y)", u, y, m_open, io=True)]
        for name in LOOPS:
            part = s["loops"][name]
            i = s["test_frequencies_hz"].index(f)
            for mode, key in (("fixed", "closed_loop"), ("gain_only", "gain_only")):
                r, yc, _ = part["_traces"][f"{mode}_{f:g}"]
                label = f"{'paper' if name == 'paper' else 'margin-lim.'} loop, {mode}"
                trs.append(Trace(label, r, yc, part[key]["M_by_frequency"][i]))
        rows.append((f"{f:g} Hz", trs))
    fig = error_grid("SMA antagonist pair (Sec. VIII-A): hysteresis left by each loop", rows,
                     note="open loop: output against the input current at the nominal amplitude; "
                          "closed loops: error y - r against the reference, M of the (r, y) loop")
    paths = [save(fig, os.path.join(directory, "sma_loops.png"))]

    fig, ax = plt.subplots(figsize=(8, 5))
    bf = np.asarray(s["bandwidth_frequencies_hz"])
    g = np.asarray(s["loops"]["paper"]["bandwidth_curves"]["open_loop"])
    ax.loglog(bf, g / g[0], color="tab:gray", lw=1.5,
              label=f"open loop (u -> y), bandwidth {s['open_loop']['bandwidth_hz']:.2f} Hz")
    styles = {"paper": "-", "margin_limited": "--"}
    for name in LOOPS:
        part = s["loops"][name]
        cur = part["bandwidth_curves"]
        for key, color, what in (("fixed_limit", "tab:orange", f"phaser, command limit "
                                                                f"{s['command_limit']:g}"),
                                 ("fixed_nominal", "tab:purple", f"phaser, command limit "
                                                                f"{s['nominal_command_limit']:g}"),
                                 ("gain_only_limit", "tab:red", "gain_only")):
            gg = np.asarray(cur[key])
            bw = (part["closed_loop"]["bandwidth_hz"] if key == "fixed_limit" else
                  part["closed_loop"]["bandwidth_hz_nominal_command"] if key == "fixed_nominal"
                  else part["gain_only"]["bandwidth_hz"])
            ax.loglog(bf, gg / gg[0], styles[name], color=color, lw=1,
                      label=f"{name.replace('_', '-')} loop, {what}: {bw:.2f} Hz")
    ax.axhline(1 / math.sqrt(2), color="k", lw=0.6, ls=":")
    ax.text(bf[0], 1 / math.sqrt(2) * 0.93, "-3 dB", fontsize=8, va="top")
    ax.set_ylim(1e-3, 3.0)  # the open loop's output vanishes above ~10 Hz (off scale)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("first-harmonic gain / its low-frequency value")
    ax.set_title("SMA: first-harmonic bandwidth, open and closed loop (the paper's Fig. 14 / 16)",
                 fontsize=10)
    ax.legend(fontsize=7.5, loc="lower left")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    paths.append(save(fig, os.path.join(directory, "sma_bandwidth.png")))
    return paths


def _plot_piezo_loops(p: dict[str, Any], directory: str) -> list[str]:
    """Per loop: the Fig. 18 plateaus' error loops of each phaser and the error over time;
    both loops: the two test points."""
    from ..plots import Trace, error_figure, error_grid, save

    labels = ("gain_only", "fixed", "variable_loop", "ideal")
    paths = []
    fs = float(p["loops"]["paper"]["_config"].rate_hz)
    for name in LOOPS:
        part = p["loops"][name]
        case = part["cases"][0]
        r, runs, k0 = part["_traces"][case["name"]]
        t = np.arange(r.size - k0) / fs
        trs = [Trace(lb, r[k0:], runs[lb][k0:], case[f"M_{lb}"], t=t) for lb in labels]
        fig = error_figure(
            f"PZT, {LOOP_TITLES[name]}: the Fig. 18 signal (stepped plateaus)", trs,
            over_time=True,
            note=f"M: mean over the plateaus' loops; variable/fixed = "
                 f"{case['M_variable'] / case['M_fixed']:.3f}; "
                 f"K {part['config']['loop_gain']:.3g}, {part['design_notes']['structure']}")
        paths.append(save(fig, os.path.join(directory, f"piezo_fig18_{name}.png")))
    rows = []
    for name in LOOPS:
        part = p["loops"][name]
        for case in part["cases"][1:]:
            r, runs, k0 = part["_traces"][case["name"]]
            k1 = int(round(fs / case["frequency_hz"]))  # after the first period, as M
            rows.append((f"{'paper' if name == 'paper' else 'margin-lim.'}, "
                         f"{_case_title(case['name'])[3:]}",
                         [Trace(lb, r[k1:], runs[lb][k1:], case[f"M_{lb}"]) for lb in labels]))
    fig = error_grid("PZT: the paper's test points (Fig. 22), the paper's loop (top) and the "
                     "margin-limited loop", rows,
                     note="error y - r against the reference after the first period; M: mean over "
                          "the loops after the first")
    paths.append(save(fig, os.path.join(directory, "piezo_points.png")))
    return paths


def _plot_phasers_bode(plt, cfgs: dict[str, dict[str, Any]], directory: str) -> str:
    """Bode plot of each designed phaser, one column per experiment (the paper's Fig. 15)."""
    from ..core.design import make_phaser

    cols = list(cfgs) or ["SMA"]
    fig, axes = plt.subplots(2, len(cols), figsize=(6.0 * len(cols), 7), sharex="col",
                             squeeze=False)
    for j, label in enumerate(cols):
        axm, axp = axes[0][j], axes[1][j]
        by_loop = cfgs.get(label, {})
        curves, seen = [], set()
        for name in LOOPS:
            cfg = by_loop.get(name)
            if cfg is None:
                continue
            f = np.geomspace(cfg.band_hz[0] / 30, 0.45 * cfg.rate_hz, 600)
            key = (cfg.order, tuple(cfg.band_hz), cfg.angle_deg)
            if key not in seen:
                seen.add(key)
                which = "both loops" if label == "PZT" else f"{name.replace('_', '-')} loop"
                curves.append((f, f"fixed lead {cfg.angle_deg:.1f} deg, order {cfg.order} "
                                  f"({which})", make_phaser(cfg, "fixed").frequency_response(f)))
            if label == "PZT" and name == "paper" and len(cfg.table_amplitudes) > 1:
                vp = make_phaser(cfg, "variable")
                for a in (cfg.table_amplitudes[0], cfg.table_amplitudes[-1]):
                    curves.append((f, f"variable at |r| = {a:.2f} ({vp.angle_at(a):.2f} deg)",
                                   vp.frequency_response(f, a)))
            for ax in (axm, axp):
                ax.axvspan(cfg.band_hz[0], cfg.band_hz[1], color="0.92", zorder=0)
        for f, text, h in curves:
            axm.semilogx(f, 20 * np.log10(np.abs(h)), lw=1, label=text)
            axp.semilogx(f, np.degrees(np.angle(h)), lw=1, label=text)
        axm.set_title(f"{label} phasers (shaded: the band "
                      + (f"{by_loop['paper'].band_hz[0]:g}-{by_loop['paper'].band_hz[1]:g} Hz"
                         if by_loop else "") + ")", fontsize=10)
        axm.set_ylabel("gain (dB)")
        axp.set_ylabel("phase (deg)")
        axp.set_xlabel("frequency (Hz)")
        axm.legend(fontsize=7.5)
        for ax in (axm, axp):
            ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return _save(fig, directory, "phasers_bode.png")


def _plot_phi_of_a(plt, p: dict[str, Any] | None, directory: str) -> str:
    """Identified lag against amplitude, with the phasers' angles (Fig. 20)."""
    from ..core.design import make_phaser

    fig, ax = plt.subplots(figsize=(6.5, 4.3))
    if p:
        a = [e["amplitude"] for e in p["lag_by_amplitude"]]
        v = [e["lag_deg"] for e in p["lag_by_amplitude"]]
        ax.plot(a, v, "o", label="PZT identified lag (first harmonic, quasistatic range)")
        cfg = p["loops"]["paper"].get("_config")
        if cfg is not None:
            vp = make_phaser(cfg, "variable")
            m = np.linspace(cfg.table_amplitudes[0], cfg.table_amplitudes[-1], 200)
            # table abscissa is in the scheduling signal's units; map back to input amplitude
            ain = np.interp(m, cfg.table_amplitudes, a)
            ax.plot(ain, [vp.angle_at(x) for x in m], "-", lw=1, label="variable phaser angle")
            ax.axhline(cfg.angle_deg, ls="--", lw=1, color="tab:orange",
                       label=f"fixed phaser angle {cfg.angle_deg:.2f} deg")
    ax.set_xlabel("input amplitude A (peak, input units)")
    ax.set_ylabel("lag phi(A) (deg)")
    ax.set_title("PZT: lag versus amplitude (the paper's Fig. 20)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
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
    """The results without their private (``_``) entries, with the acceptance, for JSON."""
    def strip(v):
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if not str(k).startswith("_")}
        return v

    out = strip(results)
    out["acceptance"] = [{"loop": c.loop, "claim": c.claim, "check": c.check,
                          "passed": c.passed, "figures": c.figures} for c in acceptance(results)]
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
