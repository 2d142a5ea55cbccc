"""``phaser-ros compare``: phase control against the compensator a user would otherwise pick.

One plant, one identification, one design procedure, one test plan -- the
feed-forward/feedback arrangements:

``gain_only``
    ``u = sat(kff r + R[K (e + I)])``: the designed loop without the phaser.
``fixed``
    The loop with the fixed lead phaser at the nominal lag.
``variable``
    The loop with the variable phaser (angle scheduled by the amplitude).
``feedforward_fixed``, ``feedforward_variable``
    ``u = sat(Φ[kff r] + R[K (e + I)])``: the phaser on the feed-forward
    only; the loop (and its margins) is ``pi``'s.
``inverse_preisach``
    ``u = sat(Inv[r] + R[K (e + I)])``: the same feedback (gain, integral
    action, roll-off, limits), the feed-forward replaced by the online inverse
    of a Preisach model fitted to the *same* identification data
    (:mod:`phaser_ros.core.inverse`).

The loop gains come from one run of the design procedure
(:func:`phaser_ros.core.actuator_id.design`, with the variable phaser so that the
stability margins are checked for every angle the phasers use) and are the
same for all four; nothing is tuned per controller.  The Preisach model's
grid size and smoothing are fixed defaults chosen on the identification
fit residual, not on the test results.

Test plan
---------
* **Grid**: every identified amplitude ``A`` x the preset's test
  frequencies; the reference is a sine (starting at its minimum) of
  amplitude ``g(A) A`` -- the output the open-loop plant produces at input
  amplitude ``A`` (``g`` the identified quasistatic gain), capped at 90 % of
  the output half range measured at the largest identified input (an SMA's
  output saturates) -- around the centre of that range.  Equal references are
  merged.  The first loop of each run (the initial curve, the loop's start-up)
  is dropped for every controller alike.
* **Fig. 18**: the paper's decreasing-amplitude / increasing-frequency signal
  as stepped plateaus (:func:`phaser_ros.core.signals.fig18_plateaus`, three
  whole loops per plateau over the grid's references), measured on the
  plateaus.

Per controller: mean over loops of ``M``, ``M`` normalised by the output
peak-to-peak and ``L`` per cell, their eq. 22 summaries (mean over the grid),
the Fig. 18 values, and the maximum tracking error ``max |r - y|`` over every
counted loop (grid and Fig. 18).  ``--json`` writes ``controllers`` (a list
of ``{name, M, M_normalized, L, max_error}`` -- eq. 22 summaries and the
overall maximum error) and the detail.

Run ``phaser-ros compare --help``.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.design import inband_gains

__all__ = [
    "CONTROLLERS",
    "TestPlan",
    "test_plan",
    "make_row_controller",
    "make_controllers",
    "run_comparison",
    "format_table",
    "verdict",
    "make_plots",
    "step_cost_us",
    "prepare",
    "read_config",
    "changed_plants",
    "run_robustness",
    "format_robustness",
    "main",
]

#: the compared controllers, in report order: ``gain_only`` is the variable
#: design's loop without its phaser; ``pi`` the best loop without any phaser or
#: model, found by the same procedure under the same margins; the others are
#: each the procedure's design for that mode
CONTROLLERS = ("gain_only", "pi", "fixed", "variable", "feedforward_fixed",
               "feedforward_variable", "inverse_preisach", "inverse_preisach_fixed",
               "inverse_preisach_variable")

#: periods per grid cell (the first loop is dropped) and Fig. 18 plateau frequencies per preset
_PRESET_TESTS = {"sma": dict(periods=3, fig18_hz=(0.01, 0.1)),
                 "piezo": dict(periods=5, fig18_hz=(0.5, 2.0))}


@dataclass(frozen=True)
class TestPlan:
    """The references every controller is run on.

    Attributes
    ----------
    fs_hz : float
        Loop rate (Hz).
    cells : tuple of dict
        Grid cells: ``amplitude`` (identified plant input, peak),
        ``reference_amplitude`` (output units), ``frequency_hz``, ``periods``.
    centre : float
        Reference centre (output units).
    fig18 : dict
        ``amplitudes`` (references, decreasing) and ``frequencies_hz`` of the
        plateaus, ``periods`` per plateau.
    extra : tuple of dict
        Cells outside the identification, reported apart (not in eq. 22):
        ``beyond range`` (a reference above the largest identified one, the
        inverse model extrapolating) and ``band edge`` (the nominal
        amplitude at the operational band's upper edge, where rate-dependent
        dynamics show).
    """

    fs_hz: float
    cells: tuple
    centre: float
    fig18: dict
    extra: tuple = ()


def test_plan(response: Any, quasistatic_hz: Sequence[float], frequencies_hz: Sequence[float],
              fs_hz: float, *, output_range: tuple[float, float], periods: int = 5,
              fig18_hz: tuple[float, float] | None = None,
              amplitudes: Sequence[float] | None = None,
              band_edge_hz: float | None = None, nominal_amplitude: float | None = None
              ) -> TestPlan:
    """Build the test plan from an identification (see the module docstring).

    Parameters
    ----------
    response : FrequencyResponse
        Identification grid.
    quasistatic_hz : (float, float)
        Flat range (for the gain ``g(A)``).
    frequencies_hz : sequence of float
        Test frequencies of the grid (Hz).
    fs_hz : float
        Loop rate (Hz).
    output_range : (float, float)
        Output range at the largest identified input (output units): sets the
        centre and the 90 % cap of the references.
    periods : int
        Periods per grid cell (>= 2; the first loop is dropped).
    fig18_hz : (float, float), optional
        First and last plateau frequency; default the test frequencies' range.
    amplitudes : sequence of float, optional
        Subset of the identified amplitudes for the grid (default all).
    band_edge_hz : float, optional
        Frequency of the ``band edge`` extra cell (none if None).
    nominal_amplitude : float, optional
        Amplitude of the ``band edge`` cell (default the middle one).
    """
    if int(periods) != periods or periods < 2:
        raise ValueError(f"periods must be an integer >= 2, got {periods!r}")
    amps = np.asarray(response.amplitudes, dtype=float)
    g = inband_gains(response, quasistatic_hz)
    lo, hi = (float(v) for v in output_range)
    if not hi > lo:
        raise ValueError(f"output_range must satisfy lo < hi, got {output_range!r}")
    centre = 0.5 * (lo + hi)
    cap = 0.9 * 0.5 * (hi - lo)
    use = amps if amplitudes is None else np.asarray(amplitudes, dtype=float)
    refs: list[tuple[float, float]] = []
    for a in use:
        ref = float(min(np.interp(a, amps, g * amps), cap))
        if not any(abs(ref - r) <= 1e-3 * max(abs(r), 1e-12) for _, r in refs):
            refs.append((float(a), ref))
    freqs = [float(f) for f in frequencies_hz]
    cells = tuple(dict(amplitude=a, reference_amplitude=r, frequency_hz=f, periods=int(periods))
                  for a, r in refs for f in freqs)
    f_lo, f_hi = fig18_hz if fig18_hz is not None else (min(freqs), max(freqs))
    ref_amps = sorted((r for _, r in refs), reverse=True)
    n = len(ref_amps)
    fig = dict(amplitudes=ref_amps,
               frequencies_hz=[float(f) for f in np.geomspace(f_lo, f_hi, n)] if n > 1 else [f_lo],
               periods=3)
    extra = []
    top = max(r for _, r in refs)
    beyond = float(min(1.3 * float(g[-1] * amps[-1]), cap))
    if beyond > 1.05 * top:
        extra.append(dict(label="beyond range", amplitude=1.3 * float(amps[-1]),
                          reference_amplitude=beyond, frequency_hz=max(freqs),
                          periods=int(periods)))
    if band_edge_hz is not None:
        a_n = float(nominal_amplitude) if nominal_amplitude is not None else float(
            amps[len(amps) // 2])
        ref = float(min(np.interp(a_n, amps, g * amps), cap))
        extra.append(dict(label="band edge", amplitude=a_n, reference_amplitude=ref,
                          frequency_hz=float(band_edge_hz),
                          periods=int(max(periods, math.ceil(2.0 * band_edge_hz)))))
    return TestPlan(float(fs_hz), cells, centre, fig, tuple(extra))


def _config_for(name: str, config: Any) -> Any:
    """The configuration row ``name`` runs: ``config`` itself or its entry in a dict of them."""
    if isinstance(config, dict):
        if name in config:
            return config[name]
        if name == "gain_only" and "variable" in config:
            return config["variable"]
        raise ValueError(f"no design for controller {name!r} (designs: {sorted(config)})")
    return config


def make_row_controller(name: str, config: Any, model: Any, initial: str = "demagnetized") -> Any:
    """A fresh controller ``name`` (one of :data:`CONTROLLERS`).

    ``config`` is one :class:`~phaser_ros.core.design.ControllerConfig` (every
    row runs its loop) or ``{name: config}`` (each row its own design).
    """
    from ..core import design

    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose from {CONTROLLERS}")
    cfg = _config_for(name, config)
    if name in design.INVERSE_MODES:
        return design.make_inverse_controller(cfg.replace(mode=name), model, initial)
    return design.make_controller(cfg, mode="gain_only" if name == "pi" else name)


def make_controllers(config: Any, model: Any, initial: str = "demagnetized") -> dict[str, Any]:
    """The controllers of one design (fresh instances)."""
    return {n: make_row_controller(n, config, model, initial) for n in CONTROLLERS}


def run_comparison(plant: Any, config: Any, model: Any, plan: TestPlan,
                   controllers: Sequence[str] = CONTROLLERS, keep_traces: bool = False,
                   progress=None, with_cost: bool = True) -> dict[str, Any]:
    """Run every controller over the test plan; return the results dictionary.

    Returns
    -------
    dict
        ``controllers``: list of ``{name, M, M_normalized, L, max_error}``
        (eq. 22 summaries over the grid, maximum error over grid and Fig. 18);
        ``cells``: per cell and controller; ``fig18``: per controller;
        ``plan``.  With ``keep_traces`` also ``_traces``.
    """
    from ..core.control import simulate_closed_loop
    from ..core.measures import loops_summary, plan_summary
    from ..core.signals import fig18_plateaus, sine

    unknown = set(controllers) - set(CONTROLLERS)
    if unknown:
        raise ValueError(f"unknown controller(s) {sorted(unknown)}; choose from {CONTROLLERS}")
    fs = plan.fs_hz
    cells_out = []
    extra_out = []
    traces: dict[str, Any] = {}
    per_ctl: dict[str, dict[str, list]] = {
        c: {"M": [], "M_normalized": [], "L": [], "max_error": []} for c in controllers}

    def run_cell(cell: dict) -> dict:
        f, a_ref, n_per = cell["frequency_hz"], cell["reference_amplitude"], cell["periods"]
        _, r = sine(a_ref, f, n_per / f, fs, offset=plan.centre)
        p = fs / f
        first = 0.5 * p + p - 2  # loops starting after the first whole period
        row = dict(cell)
        for name in controllers:
            ctl = make_row_controller(name, config, model)
            res = simulate_closed_loop(ctl, plant, r)
            row[name] = loops_summary(r, res["y"], fs, lambda lp, _f=first: lp.start >= _f)
            if keep_traces:
                key = (cell.get("label", ""), cell["amplitude"], f, name)
                traces[key] = (r, res["y"], res["u"])
            if progress:
                progress(f"{cell.get('label', '')} A={cell['amplitude']:g} f={f:g} Hz {name}: "
                         f"M={row[name]['M']:.4g}")
        return row

    for cell in plan.cells:
        row = run_cell(cell)
        for name in controllers:
            for k in per_ctl[name]:
                per_ctl[name][k].append(row[name][k])
        cells_out.append(row)
    for cell in plan.extra:
        extra_out.append(run_cell(cell))
    fig = plan.fig18
    fig_out: dict[str, Any] = {"amplitudes": fig["amplitudes"],
                               "frequencies_hz": fig["frequencies_hz"]}
    if len(fig["amplitudes"]) >= 1:
        _, r, plats = fig18_plateaus(fig["amplitudes"], fig["frequencies_hz"], fig["periods"],
                                     fs_hz=fs, offset=plan.centre)
        segs = [(pl.start, pl.stop) for pl in plats]

        def on_plateau(lp, segs=segs):
            return any(lp.start >= s0 and lp.end <= s1 - 1 for s0, s1 in segs)

        for name in controllers:
            ctl = make_row_controller(name, config, model)
            res = simulate_closed_loop(ctl, plant, r)
            fig_out[name] = loops_summary(r, res["y"], fs, on_plateau)
            if keep_traces:
                traces[("fig18", name)] = (r, res["y"], res["u"])
            if progress:
                progress(f"Fig. 18 {name}: M={fig_out[name]['M']:.4g}")
    summary = []
    for name in controllers:
        vals = per_ctl[name]
        errs = [e for e in vals["max_error"] if math.isfinite(e)]
        if name in fig_out and math.isfinite(fig_out[name]["max_error"]):
            errs.append(fig_out[name]["max_error"])
        summary.append(dict(name=name, M=_summary(vals["M"]),
                            M_normalized=_summary(vals["M_normalized"]), L=_summary(vals["L"]),
                            max_error=max(errs) if errs else math.nan))
    if with_cost:
        cost = step_cost_us(config, model, controllers, fs)
        for entry in summary:
            entry["step_cost_us"] = cost[entry["name"]]
    out = {"controllers": summary, "cells": cells_out, "fig18": fig_out, "extra": extra_out,
           "plan": {"fs_hz": fs, "centre": plan.centre, "cells": list(plan.cells), "fig18": fig,
                    "extra": list(plan.extra)}}
    if keep_traces:
        out["_traces"] = traces
    _ = plan_summary  # eq. 22 = plan_summary over the grid (see _summary)
    return out


def step_cost_us(config: Any, model: Any, controllers: Sequence[str], fs_hz: float,
                 n: int = 3000) -> dict[str, float]:
    """CPU time of one controller step (us, median of 5 runs of ``n`` steps), plant excluded."""
    r = (np.sin(2 * np.pi * np.arange(n) / n * 3.0)).tolist()
    out = {}
    for name in controllers:
        runs = []
        for _ in range(5):
            ctl = make_row_controller(name, config, model)
            ctl.reset(0.0, 0.0)
            step = ctl.step
            t0 = time.perf_counter()
            for v in r:
                step(v, 0.9 * v)
            runs.append((time.perf_counter() - t0) / n * 1e6)
        out[name] = float(np.median(runs))
    return out


def _summary(values: Sequence[float]) -> float:
    from ..core.measures import plan_summary

    vals = [v for v in values if math.isfinite(v)]
    if len(vals) != len(values) or not vals:
        return math.nan
    return plan_summary(vals)


def verdict(results: dict[str, Any]) -> list[str]:
    """Where the phaser wins and where it does not, in words, from the numbers."""
    names = [c["name"] for c in results["controllers"]]
    lines = []
    cases = [(f"A={c['amplitude']:g} ({c['reference_amplitude']:.3g} ref) {c['frequency_hz']:g} Hz",
              {n: c[n]["M"] for n in names}) for c in results["cells"]]
    if all(n in results["fig18"] for n in names):
        cases.append(("Fig. 18", {n: results["fig18"][n]["M"] for n in names}))

    def tally(a: str, b: str) -> tuple[list[str], list[str], list[str]]:
        """Cases where ``a`` has a lower / equal (within 1 %) / higher M than ``b``."""
        win, tie, lose = [], [], []
        for c, m in cases:
            if abs(m[a] - m[b]) <= 0.01 * max(m[a], m[b]):
                tie.append(c)
            elif m[a] < m[b]:
                win.append(c)
            else:
                lose.append(c)
        return win, tie, lose

    pairs = [("variable", "gain_only"), ("variable", "pi"), ("fixed", "pi"), ("variable", "fixed"),
             ("feedforward_fixed", "pi"), ("feedforward_variable", "pi"),
             ("feedforward_variable", "inverse_preisach"),
             ("variable", "inverse_preisach"), ("inverse_preisach_variable", "inverse_preisach"),
             ("inverse_preisach_fixed", "inverse_preisach")]
    for a, b in pairs:
        if a in names and b in names:
            win, tie, lose = tally(a, b)
            text = f"{a} beats {b} (lower M) in {len(win)} of {len(cases)} cases"
            if tie:
                text += f", ties (within 1 %) in {len(tie)}"
            if lose and len(lose) <= 4:
                text += "; loses in: " + "; ".join(lose)
            elif lose:
                text += f"; loses in {len(lose)} (e.g. {lose[0]})"
            lines.append(text)
    best = min(results["controllers"], key=lambda c: c["M"] if math.isfinite(c["M"]) else math.inf)
    lines.append(f"lowest eq. 22 M: {best['name']} ({best['M']:.4g})")
    for cell in results.get("extra", []):
        ranking = sorted(names, key=lambda n: cell[n]["M"])
        lines.append(f"{cell['label']} (A={cell['amplitude']:g}, ref "
                     f"{cell['reference_amplitude']:.3g}, {cell['frequency_hz']:g} Hz): best "
                     f"{ranking[0]}, then "
                     + ", ".join(ranking[1:]))
    costs = {c["name"]: c.get("step_cost_us") for c in results["controllers"]}
    if all(v is not None for v in costs.values()):
        lines.append("cost per controller step (us, CPython): " + ", ".join(
            f"{n} {v:.1f}" for n, v in costs.items()))
    return lines


def _short(name: str) -> str:
    """A column header: ``ff_`` for ``feedforward_``, ``inv`` for ``inverse_preisach``."""
    return name.replace("feedforward_", "ff_").replace("inverse_preisach", "inv")


def format_table(results: dict[str, Any], title: str = "") -> str:
    """The comparison as text: summary table, per-cell M, Fig. 18, verdict."""
    names = [c["name"] for c in results["controllers"]]
    lines = [title] if title else []
    lines.append(f"  {'controller':26s}{'M (eq.22)':>12s}{'M_norm':>10s}{'L (eq.22)':>11s}"
                 f"{'max |r-y|':>11s}{'M Fig.18':>11s}")
    for c in results["controllers"]:
        f18 = results["fig18"].get(c["name"], {}).get("M", math.nan)
        lines.append(f"  {c['name']:26s}{c['M']:12.5f}{c['M_normalized']:10.5f}{c['L']:11.4f}"
                     f"{c['max_error']:11.5f}{f18:11.5f}")
    lines.append("  M per cell (output units; ff_ = feedforward_, inv = inverse_preisach):")
    lines.append(f"  {'A (ref) f':28s}" + "".join(f"{_short(n)[:12]:>13s}" for n in names))
    for cell in results["cells"]:
        tag = (f"{cell['amplitude']:g} ({cell['reference_amplitude']:.3g}) "
               f"{cell['frequency_hz']:g} Hz")
        lines.append(f"  {tag:28s}" + "".join(f"{cell[n]['M']:13.5f}" for n in names))
    if all(n in results["fig18"] for n in names):
        lines.append(f"  {'Fig. 18 plateaus':28s}" + "".join(f"{results['fig18'][n]['M']:13.5f}"
                                                            for n in names))
    if results.get("extra"):
        lines.append("  outside the identification (not in eq. 22):")
        for cell in results["extra"]:
            tag = (f"{cell['label']} {cell['amplitude']:.3g} ({cell['reference_amplitude']:.3g}) "
                   f"{cell['frequency_hz']:g} Hz")
            lines.append(f"  {tag:28s}" + "".join(f"{cell[n]['M']:13.5f}" for n in names))
    lines.append("  verdict:")
    lines.extend(f"   - {v}" for v in verdict(results))
    return "\n".join(lines)


def make_plots(results: dict[str, Any], directory: str, prefix: str = "compare") -> list[str]:
    """Bar charts of M per cell and controller, loops and Fig. 18 errors (needs traces)."""
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(directory, exist_ok=True)
    names = [c["name"] for c in results["controllers"]]
    paths = []
    labels = [f"{c['amplitude']:g}/{c['frequency_hz']:g}Hz" for c in results["cells"]]
    have18 = all(n in results["fig18"] for n in names)
    if have18:
        labels.append("Fig.18")
    x = np.arange(len(labels))
    w = 0.8 / len(names)
    from ..plots import mode_color

    fig, ax = plt.subplots(figsize=(max(9, 0.9 * len(labels) + 5), 4.5))
    for k, n in enumerate(names):
        vals = [c[n]["M"] for c in results["cells"]]
        if have18:
            vals.append(results["fig18"][n]["M"])
        ax.bar(x + (k - (len(names) - 1) / 2) * w, vals, w, label=n, color=mode_color(n, k))
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=45, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("M (output units, log)")
    ax.set_title("Average measure M per test (lower is better)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    paths.append(os.path.join(directory, f"{prefix}_M.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    tr = results.get("_traces")
    if tr:
        paths += _plot_errors(results, tr, names, directory, prefix)
    return paths


def _plot_errors(results: dict[str, Any], tr: dict, names: Sequence[str], directory: str,
                 prefix: str) -> list[str]:
    """The error loops of every controller at the middle grid cell, and on the Fig. 18
    plateaus with the error over time (:func:`phaser_ros.apps.plots.error_figure`)."""
    import os

    from ..plots import Trace, error_figure, save

    fs = results["plan"]["fs_hz"]
    paths = []
    cell = results["cells"][len(results["cells"]) // 2]
    k0 = int(1.5 * fs / cell["frequency_hz"])  # after the first period, as M
    trs = []
    for n in names:
        r, y, _ = tr[("", cell["amplitude"], cell["frequency_hz"], n)]
        trs.append(Trace(n, r[k0:], y[k0:], cell[n]["M"]))
    fig = error_figure(
        f"compare: error loops at A = {cell['amplitude']:g} (reference amplitude "
        f"{cell['reference_amplitude']:.3g}), {cell['frequency_hz']:g} Hz", trs, ncols=5,
        note="error y - r against the reference after the first period; M: mean over those "
             "loops (output units)")
    paths.append(save(fig, os.path.join(directory, f"{prefix}_error_loops.png")))
    if ("fig18", names[0]) in tr:
        f18 = results["fig18"]
        # from the first plateau's first maximum on (the start-up step is no loop)
        k0 = int(0.5 * fs / f18["frequencies_hz"][0])
        trs = []
        for n in names:
            r, y, _ = tr[("fig18", n)]
            trs.append(Trace(n, r[k0:], y[k0:], f18[n]["M"], t=np.arange(r.size - k0) / fs))
        fig = error_figure(
            "compare: the Fig. 18 signal (stepped plateaus, amplitude "
            f"{f18['amplitudes'][0]:.3g} to {f18['amplitudes'][-1]:.3g}, "
            f"{f18['frequencies_hz'][0]:g} to {f18['frequencies_hz'][-1]:g} Hz)", trs,
            over_time=True, ncols=5,
            note="M: mean over the plateaus' loops (output units)")
        paths.append(save(fig, os.path.join(directory, f"{prefix}_fig18_error.png")))
    return paths


# ---------------------------------------------------------------------------
# robustness: design on the nominal plant, run on a changed one
# ---------------------------------------------------------------------------
def changed_plants(preset: str) -> list[tuple[str, Any]]:
    """The changed plants of the robustness section: ``[(label, Transducer), ...]``.

    Hysteresis weight +-20 %, coercivity +-15 % (the relays' switching
    spread: ``coercivity`` and ``coercivity_scale`` together), plant gain -10 %
    (hysteresis weight and linear gain), resonance (piezo) or thermal corner
    (SMA) -10 %, and sensor noise of 0.2 % of the largest identified output.
    """
    import copy

    from ..core.transducer import PRESETS, _build

    info = PRESETS[preset]
    fs = float(info.fs_hz)

    def make(label, edit=None, noise=0.0):
        params = copy.deepcopy(info.params)
        if edit is not None:
            edit(params)
        return label, _build(preset, params, fs, noise, 1)

    def ev(key, factor):
        def edit(p):
            parts = p["everett"] if isinstance(p["everett"], list) else [p["everett"]]
            for part in parts:
                for k in key:
                    part[k] = part[k] * factor
        return edit

    def gain(p):
        ev(("weight",), 0.9)(p)
        p["linear_gain"] *= 0.9

    def dyn(p):
        if "resonance_hz" in p:
            p["resonance_hz"] *= 0.9
        else:
            p["cutoff_hz"] *= 0.9

    out_peak = float(info.amplitudes[-1]) * (1.2 if preset == "piezo" else 0.5)
    return [make("nominal"),
            make("hysteresis weight +20 %", ev(("weight",), 1.2)),
            make("hysteresis weight -20 %", ev(("weight",), 0.8)),
            make("coercivity +15 %", ev(("coercivity", "coercivity_scale"), 1.15)),
            make("coercivity -15 %", ev(("coercivity", "coercivity_scale"), 0.85)),
            make("gain -10 %", gain),
            make("resonance -10 %" if preset == "piezo" else "thermal corner -10 %", dyn),
            make("sensor noise", noise=0.002 * out_peak)]


def run_robustness(preset: str, config: Any, model: Any, plan: TestPlan,
                   controllers: Sequence[str] = CONTROLLERS) -> dict[str, Any]:
    """Every design (made on the nominal plant) run on each changed plant over the grid.

    Returns ``{plant label: {controller: eq. 22 M}}`` plus ``max_error`` per
    plant and controller (grid cells only, no Fig. 18).
    """
    out: dict[str, Any] = {}
    for label, plant in changed_plants(preset):
        sub = TestPlan(plan.fs_hz, plan.cells, plan.centre,
                       dict(plan.fig18, amplitudes=[]), ())
        res = run_comparison(plant, config, model, sub, controllers, with_cost=False)
        out[label] = {c["name"]: {"M": c["M"], "max_error": c["max_error"]}
                      for c in res["controllers"]}
    return out


def format_robustness(rob: dict[str, Any]) -> str:
    """The robustness section as text: eq. 22 M per changed plant and controller."""
    labels = list(rob)
    names = list(next(iter(rob.values())))
    lines = ["robustness (designed on the nominal plant; eq. 22 M on the changed plant):",
             f"  {'plant':26s}" + "".join(f"{_short(n)[:14]:>15s}" for n in names) + "   best"]
    for lab in labels:
        row = rob[lab]
        best = min(names, key=lambda n: row[n]["M"] if math.isfinite(row[n]["M"]) else math.inf)
        lines.append(f"  {lab:26s}" + "".join(f"{row[n]['M']:15.5f}" for n in names)
                     + f"   {best}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------
def _output_range(ident_results: Sequence[dict], response: Any) -> tuple[float, float]:
    """Output range at the largest identified input (lowest frequency), from the segment results."""
    best = None
    for r in ident_results:
        if r.get("kind") not in ("id", "margin") or r.get("y_min") is None:
            continue
        key = (r["amplitude"], -r["frequency_hz"])
        if best is None or key > best[0]:
            best = (key, (r["y_min"], r["y_max"]))
    if best is None:
        amps = np.asarray(response.amplitudes)
        g = np.asarray(response.gain)[:, 0]
        half = float(g[-1] * amps[-1]) / 0.9
        return (-half, half)
    return best[1]


def read_config(path: str) -> tuple[Any, str | None]:
    """The controller configuration and the preset of any ``--params-file`` the node takes.

    A file ``identify`` wrote (preset in its ``# preset:`` note) or one for
    the whole graph (``config/<preset>.yaml``: the actuator section names the
    preset); the controller node's own parameters in it are skipped.
    Returns ``(ControllerConfig, preset or None)``.
    """
    import yaml

    from ..core.design import ControllerConfig
    from ..core.transducer import PRESETS

    text = Path(path).read_text(encoding="utf-8")
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: not YAML ({exc})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a ROS 2 parameter file")
    config = ControllerConfig.from_ros_params(doc)
    m = re.search(r"^#\s*preset:\s*(\S+)\s*$", text, re.M)
    act = doc.get("actuator", {})
    act = act.get("ros__parameters", {}) if isinstance(act, dict) else {}
    if m and m.group(1) in PRESETS:
        return config, m.group(1)
    if act.get("preset") in PRESETS:
        return config, act["preset"]
    return config, None


def prepare(preset: str | None = None, config_path: str | None = None, quick: bool = False,
            log=None) -> dict[str, Any]:
    """Plant, design, model, test plan (and the offline identification, None with an
    identification file) for ``--preset`` or ``--config`` (see ``main``)."""
    from ..core import actuator_id as ident_mod
    from ..core.excitation import default_plan
    from ..core.inverse import PreisachModel
    from ..core.transducer import PRESETS, make_transducer

    log = log or (lambda s: None)
    config = user_cfg = None
    data = ident = None
    if config_path is not None:
        config, found = read_config(config_path)
        user_cfg = config
        preset = preset or found
        side = Path(config_path).with_suffix(".identification.json")
        if side.exists():
            data = json.loads(side.read_text(encoding="utf-8"))
            log(f"identification data and Preisach model from {side}")
    if preset is None:
        raise ValueError("no plant: give --preset (or a --config written by identify for a preset)")
    info = PRESETS[preset]
    plant = make_transducer(preset)
    if data is not None and data.get("preisach_model") and data.get("response"):
        response = ident_mod.response_from_dict(data["response"])
        model = PreisachModel.from_dict(data["preisach_model"])
        q = tuple(data["checks"]["quasistatic_hz"])
        seg_results = data.get("segments", [])
        source = f"identification file ({data.get('source')})"
        # every row runs the given loop (pi: the same loop without phaser -- the
        # identification file holds no margin runs to design another)
        config = {n: config for n in CONTROLLERS}
    else:
        plan = default_plan(preset, quick=quick)
        log(f"offline identification of {preset} ({plan.duration_s:.0f} s of excitation)")
        ident = ident_mod.offline_identification(preset, plan)
        checks = ident_mod.check(ident, nominal_amplitude=info.nominal_amplitude)
        if not checks["ok"]:
            raise ValueError("offline identification refused: " + "; ".join(checks["problems"]))
        q = tuple(checks["quasistatic_hz"])
        response = ident.response
        model = ident_mod.fit_model(ident, q)
        seg_results = [dict(kind=r.segment.kind, amplitude=r.segment.amplitude,
                            frequency_hz=r.segment.frequency_hz, y_min=r.y_min, y_max=r.y_max)
                       for r in ident.results]
        source = "offline identification (phaser-ros identify --offline)"
        designs = ident_mod.design(ident, model=model, all_modes=True, log=log,
                                   n_simulated=2 if quick else None, switch_safe=False)
        if config is None:  # each row its own design by the one procedure
            config = {**designs, "pi": designs["gain_only"], "gain_only": designs["variable"]}
        else:
            config = {**{n: config for n in CONTROLLERS}, "pi": designs["gain_only"]}
    notes = []
    if user_cfg is not None and user_cfg.mode not in ("variable", "gain_only"):
        notes.append(f"the configuration was designed for mode {user_cfg.mode!r}: its stability "
                     "margins were checked for that phaser's angle only, not for the variable "
                     "phaser's range")
        for n in notes:
            log(f"note: {n}")
    tests = _PRESET_TESTS.get(preset, {})
    amps = None
    if quick:
        all_a = np.asarray(response.amplitudes)
        amps = all_a[[0, len(all_a) // 2, len(all_a) - 1]] if all_a.size > 2 else all_a
    plan_t = test_plan(response, q, info.test_frequencies_hz, _config_for("variable", config).rate_hz,
                       output_range=_output_range(seg_results, response),
                       periods=3 if quick else tests.get("periods", 5),
                       fig18_hz=tests.get("fig18_hz"), amplitudes=amps,
                       band_edge_hz=float(info.band_hz[1]),
                       nominal_amplitude=float(info.nominal_amplitude))
    return dict(preset=preset, plant=plant, config=config, model=model, plan=plan_t,
                source=source, quasistatic_hz=q, notes=notes, identification=ident)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="phaser-ros compare",
        description="Compare gain_only, fixed phaser, variable phaser and an inverse-Preisach "
                    "feed-forward (same plant, same loop gains, same test plan).")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", choices=("sma", "piezo"),
                     help="simulated plant; identify and design offline (default piezo)")
    src.add_argument("--config", metavar="YAML",
                     help="controller parameter file from phaser-ros identify (its "
                          ".identification.json beside it supplies the Preisach model)")
    p.add_argument("--plant", choices=("sma", "piezo"),
                   help="with --config: the simulated plant (default: the YAML's preset note)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--plots", metavar="DIR", help="write the figures (PNG) into DIR")
    p.add_argument("--robustness", action="store_true",
                   help="also run every design on changed plants (hysteresis weight +-20 %%, "
                        "coercivity +-15 %%, gain -10 %%, resonance -10 %%, sensor noise)")
    p.add_argument("--quick", action="store_true",
                   help="reduced identification and test plan (smoke tests)")
    return p


def main(argv: list[str] | None = None) -> int:
    """``phaser-ros compare [--preset P | --config YAML] [--json FILE] [--plots DIR]``."""
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    t0 = time.perf_counter()
    try:
        preset = args.plant or args.preset or (None if args.config else "piezo")
        setup = prepare(preset, args.config, args.quick,
                        log=lambda s: print(s, file=sys.stderr))
    except (ValueError, OSError) as exc:
        print(f"phaser-ros compare: {exc}", file=sys.stderr)
        return 2
    cfg = setup["config"]
    results = run_comparison(setup["plant"], cfg, setup["model"], setup["plan"],
                             keep_traces=bool(args.plots))
    results["preset"] = setup["preset"]
    results["source"] = setup["source"]
    results["notes"] = setup["notes"]
    results["design"] = {}
    for name in CONTROLLERS:
        c = _config_for(name, cfg)
        results["design"][name] = {
            "mode": c.mode, "structure": c.notes.get("structure", "(given)"),
            "loop_gain": c.loop_gain, "integral_hz": c.integral_hz,
            "integral_leak_hz": c.integral_leak_hz, "feedforward_gain": c.feedforward_gain,
            "rolloff_hz": c.rolloff_hz, "notch_hz": c.notch_hz, "lag_hz": c.lag_hz,
            "lag_ratio": c.lag_ratio, "angle_deg": c.angle_deg,
            "table_angles_deg": list(c.table_angles_deg),
            "gain_margin_db": c.notes.get("gain_margin_db"),
            "phase_margin_deg": c.notes.get("phase_margin_deg"),
            "sensitivity_peak": c.notes.get("sensitivity_peak")}
    if args.robustness:
        results["robustness"] = run_robustness(setup["preset"], cfg, setup["model"],
                                               setup["plan"])
    rep = setup["model"].report
    results["preisach_model"] = {"grid": setup["model"].everett.n,
                                 "u_range": list(setup["model"].u_range),
                                 "linear_gain": setup["model"].linear_gain,
                                 "fit_relative_rms": None if rep is None else rep.relative_rms}
    results["runtime_s"] = time.perf_counter() - t0
    title = f"{setup['preset']}: {setup['source']}; designs (margins on every identified row):"
    for name, d in results["design"].items():
        gm, pm, ms = d["gain_margin_db"], d["phase_margin_deg"], d["sensitivity_peak"]
        title += (f"\n  {name:26s} {d['structure']}, K {d['loop_gain']:.4g}"
                  + (f"; GM {gm:.2f} dB, PM {pm:.1f} deg, Ms {ms:.3f}" if gm is not None else ""))
    print(format_table(results, title))
    if "robustness" in results:
        print(format_robustness(results["robustness"]))
    print(f"runtime {results['runtime_s']:.1f} s")
    if args.json:
        from ..jsonable import jsonable

        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(jsonable({k: v for k, v in results.items() if not k.startswith("_")}), fh,
                      indent=1)
        print(f"wrote {args.json}")
    if args.plots:
        for path in make_plots(results, args.plots, prefix=f"compare_{setup['preset']}"):
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
