"""Figures of the tracking error a control engineer reads at a glance (matplotlib, Agg).

One layout for ``demo``, ``compare``, ``reproduce`` and ``analyze``:

* the **open loop** on its own axes (its error is two orders of magnitude
  larger than any closed loop's and would flatten them);
* one axes **per closed-loop mode**, all on one error scale, so that the
  modes are told apart by panel, by colour and by the ``M`` printed in each;
* optionally the **error over time** (the Fig. 18 signal: where along the
  decaying amplitude the error grows) under the reference it tracks.

The error is ``y - r`` in the plant's output units; ``M`` is the paper's
average measure of the (r, y) loops, in output units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["Trace", "mode_color", "error_figure", "error_grid", "error_scale", "lowpass_stretches",
           "save"]

#: one colour per mode, the same in every figure
_COLORS = {
    "open_loop": "tab:gray", "gain_only": "tab:red", "fixed": "tab:orange",
    "variable": "tab:blue", "variable_loop": "tab:blue",
    "variable_instantaneous": "tab:cyan", "ideal": "black",
    "feedforward_fixed": "tab:brown", "feedforward_variable": "tab:purple",
    "inverse_preisach": "tab:green", "inverse_preisach_fixed": "tab:olive",
    "inverse_preisach_variable": "tab:pink", "pi": "darkred",
}
_SPARE = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


@dataclass
class Trace:
    """One run to draw: reference ``r`` and output ``y`` (output units) and its M.

    ``t`` (s) for the error-over-time panel; ``M`` and ``M_spread`` (output
    units; NaN: not given) are printed in the run's panel.  With
    ``smooth_hz`` (and ``t``) the error is drawn low-passed there (zero-phase
    4th-order Butterworth per stretch of evenly spaced samples), the raw
    error faint behind it: a live loop's late samples ring the plant's
    resonance, and those rings would hide the hysteresis the loop leaves.
    """

    label: str
    r: np.ndarray
    y: np.ndarray
    M: float = math.nan
    M_spread: float = math.nan
    t: np.ndarray | None = None
    smooth_hz: float = 0.0
    #: draw ``y`` against ``r`` (an open loop's input/output loop, ``r`` the input) on its
    #: own scale instead of the error
    io: bool = False

    @property
    def e(self) -> np.ndarray:
        """The raw error ``y - r``."""
        return np.asarray(self.y, dtype=float) - np.asarray(self.r, dtype=float)

    @property
    def e_shown(self) -> np.ndarray:
        """The error as drawn: low-passed at ``smooth_hz`` when given, else raw."""
        e = self.e
        if not self.smooth_hz or self.t is None or e.size < 50:
            return e
        return lowpass_stretches(e, np.asarray(self.t, dtype=float), self.smooth_hz)


def _broken(t, *arrays):
    """``arrays`` with a NaN inserted at each gap of ``t`` longer than 1.5 median spacings,
    so that a line is not drawn across samples that were never received."""
    if t is None or len(t) < 3:
        return arrays
    t = np.asarray(t, dtype=float)
    dt = float(np.median(np.diff(t)))
    gaps = np.flatnonzero(np.diff(t) > 1.5 * dt) + 1
    if gaps.size == 0:
        return arrays
    return tuple(np.insert(np.asarray(a, dtype=float), gaps, np.nan) for a in arrays)


def lowpass_stretches(x: np.ndarray, t_s: np.ndarray, cutoff_hz: float) -> np.ndarray:
    """Zero-phase low-pass of ``x`` per stretch of evenly spaced ``t_s`` (s).

    The sample period is the median spacing; a gap longer than 1.5 periods
    starts a new stretch (filtering across it would invent a step).
    Stretches too short to filter are kept raw.  NaN stays NaN.
    """
    from scipy.signal import butter, sosfiltfilt

    x = np.asarray(x, dtype=float).copy()
    if x.size < 2:
        return x
    dt = float(np.median(np.diff(t_s)))
    fs = 1.0 / dt if dt > 0 else 0.0
    if not cutoff_hz < 0.5 * fs:
        return x
    sos = butter(4, cutoff_hz, "lowpass", fs=fs, output="sos")
    breaks = np.flatnonzero(np.diff(t_s) > 1.5 * dt) + 1
    for seg in np.split(np.arange(x.size), breaks):
        ok = seg[np.isfinite(x[seg])]
        if ok.size > 30:
            x[ok] = sosfiltfilt(sos, x[ok])
    return x


def mode_color(label: str, i: int = 0) -> str:
    """The colour of a mode, or of the mode after the last ", " of a label ("paper loop,
    fixed"); open loops gray; a spare one, by index, for unknown labels."""
    if label.startswith("open"):
        return _COLORS["open_loop"]
    return _COLORS.get(label) or _COLORS.get(label.rsplit(", ", 1)[-1]) or _SPARE[i % len(_SPARE)]


def error_scale(errors: Sequence[np.ndarray], clip_factor: float = 4.0) -> tuple[float, float]:
    """Half range of a shared error axis: ``(limit, largest |e|)`` (output units).

    The limit covers every sample unless a few samples (rings of a kick, a
    start-up step) exceed ``clip_factor`` times the 99.5th percentile of
    ``|e|``; then it is that bound and the figure says what it clipped.
    """
    vals = np.concatenate([np.abs(np.asarray(e, dtype=float)) for e in errors]) \
        if errors else np.zeros(1)
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return 1.0, 0.0
    top = float(np.max(vals))
    p = float(np.percentile(vals, 99.5))
    lim = top if top <= clip_factor * p or p == 0 else clip_factor * p
    return 1.08 * lim if lim > 0 else 1.0, top


def _m_text(tr: Trace) -> str:
    if not math.isfinite(tr.M):
        return ""
    s = f"M = {tr.M:.3g}"
    if math.isfinite(tr.M_spread):
        s += f" ± {tr.M_spread:.2g}"
    return s


def _label_box(ax, text: str, color: str) -> None:
    if text:
        ax.text(0.03, 0.95, text, transform=ax.transAxes, va="top", ha="left", fontsize=10,
                color=color, fontweight="bold",
                bbox=dict(boxstyle="round,pad=0.3", fc="white", ec=color, alpha=0.9))


def error_figure(title: str, closed: Sequence[Trace], open_loop: Trace | None = None,
                 over_time: bool = False, units: str = "output units", note: str = "",
                 ncols: int = 5):
    """Error loops ``y - r`` against ``r``: the open loop apart, one axes per closed mode.

    Parameters
    ----------
    title : str
        Figure title.
    closed : sequence of Trace
        The closed-loop runs, drawn on one shared error scale.
    open_loop : Trace, optional
        Drawn on its own axes (its own scale), first.
    over_time : bool
        Add the reference and every closed-loop error against time (needs
        each trace's ``t``, s).
    units : str
        Units of ``r``, ``y`` and ``M``.
    note : str
        A line printed under the title (what M is averaged over, ...).
    ncols : int
        Panels per row (more wrap onto further rows).

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt

    panels = ([open_loop] if open_loop is not None else []) + list(closed)
    n = min(max(1, len(panels)), ncols)
    nrows = -(-max(1, len(panels)) // n)
    h_top = 3.9 * nrows + 0.7
    fig = plt.figure(figsize=(max(9.0, 3.5 * n), h_top + (4.4 if over_time else 0.0)))
    if over_time:
        many = len(closed) > 4  # the legend goes under the time axis
        outer = fig.add_gridspec(2, 1, height_ratios=[h_top, 4.6], hspace=0.32 / nrows,
                                 top=1.0 - 1.1 / fig.get_figheight(),
                                 bottom=(1.35 if many else 0.6) / fig.get_figheight(),
                                 left=0.085, right=0.98)
        top_gs = outer[0].subgridspec(nrows, n, wspace=0.35, hspace=0.55)
        low_gs = outer[1].subgridspec(2, 1, height_ratios=[1.0, 2.6], hspace=0.06)
    else:
        top_gs = fig.add_gridspec(nrows, n, wspace=0.35, hspace=0.55,
                                  top=1.0 - 1.0 / fig.get_figheight(),
                                  bottom=0.8 / fig.get_figheight(), left=0.085, right=0.98)
    shown = {id(tr): tr.e_shown for tr in panels}
    lim, top = error_scale([shown[id(tr)] for tr in closed])
    raw_top = max((float(np.nanmax(np.abs(tr.e))) for tr in closed if tr.e.size), default=0.0)
    first_closed = None
    for j, tr in enumerate(panels):
        is_open = open_loop is not None and tr is open_loop
        color = mode_color(tr.label, j)
        ax = fig.add_subplot(top_gs[j // n, j % n], sharey=None if is_open else first_closed)
        if not is_open and first_closed is None:
            first_closed = ax
        r_b, e_b, s_b = _broken(tr.t, tr.r, tr.e, shown[id(tr)])
        if tr.smooth_hz and tr.t is not None:
            ax.plot(r_b, e_b, lw=0.5, color=color, alpha=0.18)
        ax.plot(r_b, s_b, lw=0.8, color=color)
        ax.axhline(0.0, color="k", lw=0.5, alpha=0.5)
        ax.set_title("open loop (loop gain 0)" if is_open and tr.label == "open_loop"
                     else ("open loop: " if is_open else "closed loop: ") + tr.label,
                     fontsize=10, color=color)
        ax.set_xlabel(f"reference r ({units})")
        if is_open or ax is first_closed or j % n == 0:
            ax.set_ylabel(f"error y - r ({units})")
        if not is_open:
            ax.set_ylim(-lim, lim)
        ax.grid(True, alpha=0.3)
        ax.ticklabel_format(axis="y", style="plain", useOffset=False)
        _label_box(ax, _m_text(tr), color)
    foot = []
    if any(tr.smooth_hz and tr.t is not None for tr in closed):
        hz = max(tr.smooth_hz for tr in closed)
        foot.append(f"bold: error low-passed at {hz:g} Hz (zero-phase); faint: raw, rings up "
                    f"to ±{raw_top:.2g} after late samples")
    if top > lim:
        foot.append(f"closed-loop axes clipped at ±{lim:.2g} (largest |e| {top:.2g})")
    if foot:
        fig.text(0.99, 0.004, "; ".join(foot), ha="right", va="bottom", fontsize=8)
    if over_time:
        ax_r = fig.add_subplot(low_gs[0])
        ax_e = fig.add_subplot(low_gs[1], sharex=ax_r)
        # the reference of the run with the most samples received (the fewest gaps)
        ref = max((tr for tr in panels if tr.t is not None), key=lambda tr: len(tr.t),
                  default=None)
        if ref is not None:
            ax_r.plot(*_broken(ref.t, ref.t, ref.r), lw=0.7, color="k")
        ax_r.set_ylabel(f"r ({units})")
        ax_r.set_title("reference and closed-loop error over time", fontsize=10)
        ax_r.grid(True, alpha=0.3)
        plt.setp(ax_r.get_xticklabels(), visible=False)
        # largest error first, so that the smaller ones are drawn on top
        drawn = [tr for tr in closed if tr.t is not None]
        for tr in sorted(drawn, key=lambda tr: -float(np.nanmax(np.abs(shown[id(tr)])))):
            ax_e.plot(*_broken(tr.t, tr.t, shown[id(tr)]), lw=0.7, color=mode_color(tr.label, panels.index(tr)),
                      alpha=0.9)
        for tr in drawn:  # legend in the panels' order
            ax_e.plot([], [], color=mode_color(tr.label, panels.index(tr)),
                      label=f"{tr.label}  {_m_text(tr)}")
        ax_e.set_ylim(-lim, lim)
        ax_e.axhline(0.0, color="k", lw=0.5, alpha=0.5)
        ax_e.set_xlabel("time (s)")
        ax_e.set_ylabel(f"error y - r ({units})")
        ax_e.ticklabel_format(axis="y", style="plain", useOffset=False)
        ax_e.grid(True, alpha=0.3)
        if drawn and many:
            ax_e.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16),
                        ncol=min(5, len(drawn)))
        elif drawn:
            ax_e.legend(fontsize=8, loc="upper right", ncol=min(4, len(drawn)))
    fig.suptitle(title, fontsize=12, y=1.0 - 0.12 / fig.get_figheight())
    if note:
        fig.text(0.5, 1.0 - 0.45 / fig.get_figheight(), note, ha="center", va="top",
                 fontsize=8.5, style="italic")
    return fig


def error_grid(title: str, rows: Sequence[tuple[str, Sequence[Trace]]],
               units: str = "output units", input_units: str = "input units", note: str = ""):
    """Error loops on a grid: one row per test (its title first), one axes per trace.

    In each row the error axes share one scale; a trace with ``io`` (an open
    loop) is drawn as ``y`` against its input ``r`` on its own axes.  ``M``
    is printed in every axes.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt

    n = max(len(trs) for _, trs in rows)
    fig, axes = plt.subplots(len(rows), n, figsize=(max(9.0, 3.3 * n), 3.3 * len(rows) + 1.2),
                             squeeze=False)
    for i, (row_title, trs) in enumerate(rows):
        err = [tr for tr in trs if not tr.io]
        lim, top = error_scale([tr.e for tr in err])
        first = None
        for j in range(n):
            ax = axes[i][j]
            if j >= len(trs):
                ax.set_visible(False)
                continue
            tr = trs[j]
            color = mode_color(tr.label, j)
            if tr.io:
                ax.plot(tr.r, tr.y, lw=0.8, color=color)
                ax.set_xlabel(f"input u ({input_units})")
                ax.set_ylabel(f"output y ({units})")
            else:
                if first is not None:
                    ax.sharey(first)
                else:
                    first = ax
                    ax.set_ylabel(f"error y - r ({units})")
                ax.plot(tr.r, tr.e, lw=0.8, color=color)
                ax.axhline(0.0, color="k", lw=0.5, alpha=0.5)
                ax.set_ylim(-lim, lim)
                ax.set_xlabel(f"reference r ({units})")
                ax.ticklabel_format(axis="y", style="plain", useOffset=False)
                if top > lim:
                    ax.text(0.97, 0.03, f"clipped: |e| up to {top:.2g}", transform=ax.transAxes,
                            ha="right", va="bottom", fontsize=7)
            ax.set_title(f"{row_title}: {tr.label}", fontsize=9, color=color)
            ax.grid(True, alpha=0.3)
            _label_box(ax, _m_text(tr), color)
    fig.suptitle(title, fontsize=12, y=0.995)
    if note:
        fig.text(0.5, 1.0 - 0.55 / fig.get_figheight(), note, ha="center", va="top",
                 fontsize=8.5, style="italic")
    fig.tight_layout(rect=(0, 0, 1, 1.0 - 0.75 / fig.get_figheight()))
    return fig


def save(fig, path) -> str:
    """Save ``fig`` as PNG (dpi 110), close it, return ``str(path)``."""
    import matplotlib.pyplot as plt

    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
