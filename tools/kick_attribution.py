#!/usr/bin/env python3
"""Attribute the 200 Hz ringing events of a traced demo to their timing cause.

Usage: ``tools/kick_attribution.py TRACE_DIR [--threshold 0.005] [--json FILE]``

TRACE_DIR holds ``actuator_trace.npz``, ``controller_trace.npz`` and
``setpoint_trace.npz`` written by the nodes with ``PHASER_ROS_TRACE_DIR``
set (:mod:`phaser_ros.ros.trace`; ``phaser-ros demo`` passes its environment
on). All three loops tick on the host's CLOCK_MONOTONIC grid (actuator and
setpoint at phase 0, the controller ``phase_us`` later), so each row gets a
grid index ``k = floor(deadline / period + 1/4)``. Per actuator tick k, from the
joined stamps:

* ``cmd_missing``: the command applied at tick k is not the one of the
  controller cycle of grid k-1 (published in the period before the tick) but
  an older one -- sub-classified ``cmd_ctrl_skipped`` (that controller cycle
  never ran: an overrun), ``cmd_ctrl_late`` (it ran, but started late, after
  tick k) or ``cmd_transport_late`` (it ran in time, its command reached the
  actuator after tick k);
* ``cmd_ahead``: it applied a later tick's command (a late-running tick took
  a command sent after its own deadline);
* ``act_late``, ``act_skipped``: the actuator's tick started 300 us or more
  late, or never ran (its loop skipped it);
* ``fb_old``: the controller cycle of grid k ran on a displacement older than
  tick k's (fb 2: wait timed out, held; fb 3: extrapolated, ``fb_extrapolated``);
* ``fb_ahead``: it ran on a later tick's (a late or caught-up controller cycle);
* ``ref_missed``: its reference sample is not the one for its instant (its own
  tick's, or for a cycle on a later tick's displacement, up to 3 on, that tick's);
* ``ctrl_late``: the controller cycle started a whole period or more late.

Ringing events: the 100 Hz high-pass (4th-order Butterworth, zero phase, as
the demo's error_band_peaks) of the controller's tracking error r - y per
stretch of consecutive cycles; an event starts where |hp| first exceeds the
threshold after at least 30 ms below it. Each event is attributed to the
anomalies at ticks [onset - 6, onset + 8] (the zero-phase filter rises a
few samples before the kick; all of them listed, the primary cause is the
earliest). Moving segments of the reference are the demo's runs;
the sine runs are those of amplitude ~3 and ~5.75 s.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.signal import butter, sosfiltfilt

PERIOD_NS = 1_000_000
#: an actuator tick this late (its process starved: commands not taken in)
ACT_LATE_NS = 300_000
#: primary cause among the anomalies of the earliest tick: the root ones first
PRECEDENCE = ("act_skipped", "act_late", "ctrl_skipped", "ctrl_late", "cmd_ctrl_skipped",
              "cmd_ctrl_late", "cmd_transport_late", "fb_extrapolated", "fb_old", "fb_ahead",
              "ref_missed", "cmd_ahead", "cmd_missing")
FS = 1000.0
#: periods a late cycle's reference moves on with its feedback (reference_instant_ns)
REF_SHIFT_MAX = 3


def _load(d: Path, name: str) -> dict:
    with np.load(d / f"{name}_trace.npz") as z:
        return {k: z[k] for k in z.files}


def grid(deadline_ns: np.ndarray) -> np.ndarray:
    """Grid index of each deadline: phase 0 (actuator, setpoint; a deadline on the multiple
    may read a few ns below it) and phase < 0.75 period (the controller) alike."""
    return (deadline_ns + PERIOD_NS // 4) // PERIOD_NS


def anomalies(act: dict, ctl: dict, sp: dict) -> dict[str, set]:
    """Grid ticks of each anomaly kind (see the module docstring)."""
    out: dict[str, set] = {k: set() for k in (
        "cmd_missing", "cmd_ctrl_skipped", "cmd_ctrl_late", "cmd_transport_late", "fb_old",
        "fb_extrapolated", "fb_ahead", "ref_missed", "ctrl_late", "act_skipped", "act_late",
        "ctrl_skipped", "cmd_ahead")}
    ka = grid(act["deadline_ns"])
    kc = grid(ctl["deadline_ns"])
    ks = grid(sp["deadline_ns"])
    ctl_by_cmd = {int(ns): i for i, ns in enumerate(ctl["cmd_ns"])}
    ctl_by_k = {}
    for i, k in enumerate(kc):
        ctl_by_k.setdefault(int(k), i)  # first run of that grid slot
    act_by_pub = {int(ns): int(k) for ns, k in zip(act["pub_ns"], ka)}
    sp_at = {int(st): int(k) + 2 for st, k in zip(sp["stamp_ns"], ks)}  # 2 periods ahead
    kc_set = set(int(k) for k in kc)
    for k in sorted(set(int(x) for x in np.flatnonzero(np.diff(ka) > 1))):
        for m in range(int(ka[k]) + 1, int(ka[k + 1])):
            out["act_skipped"].add(m)
    # commands at the actuator
    for i, k in enumerate(ka):
        k = int(k)
        if act["t_ns"][i] - act["deadline_ns"][i] >= ACT_LATE_NS:
            out["act_late"].add(k)
        if act["timed_out"][i]:
            continue
        j = ctl_by_cmd.get(int(act["cmd_stamp_ns"][i]))
        if j is None:
            continue
        if int(kc[j]) > k - 1:
            out["cmd_ahead"].add(k)
        if int(kc[j]) < k - 1:
            out["cmd_missing"].add(k)
            want = ctl_by_k.get(k - 1)
            if (k - 1) not in kc_set or want is None:
                out["cmd_ctrl_skipped"].add(k)
            elif ctl["t_ns"][want] >= act["t_ns"][i] or ctl["cmd_ns"][want] > act["pub_ns"][i]:
                out["cmd_ctrl_late"].add(k)
            else:
                out["cmd_transport_late"].add(k)
    # feedback, reference, lateness at the controller
    for i, k in enumerate(kc):
        k = int(k)
        fb = int(ctl["fb"][i])
        used = act_by_pub.get(int(ctl["disp_stamp_ns"][i]))
        if fb in (2, 3) or (used is not None and used < k):
            out["fb_old"].add(k)
            if fb == 3:
                out["fb_extrapolated"].add(k)
        elif used is not None and used > k:
            out["fb_ahead"].add(k)
        # a cycle on a later tick's displacement takes that tick's reference (the
        # controller's reference_instant_ns, 1..3 periods on): that is its instant
        want = used if used is not None and k < used <= k + REF_SHIFT_MAX else k
        at = sp_at.get(int(ctl["ref_stamp_ns"][i]))
        if at is not None and at != want:
            out["ref_missed"].add(k)
        if ctl["t_ns"][i] - ctl["deadline_ns"][i] >= PERIOD_NS:
            out["ctrl_late"].add(k)
    for m in range(int(kc[0]), int(kc[-1])):
        if m not in kc_set:
            out["ctrl_skipped"].add(m)
    return out


def segments(ctl: dict) -> list[tuple[int, int]]:
    """Index ranges [i0, i1) of the controller trace where the reference moves."""
    r = ctl["r"]
    moving = np.flatnonzero(np.diff(r) != 0) + 1
    if moving.size == 0:
        return []
    splits = np.flatnonzero(np.diff(moving) > 200) + 1
    return [(int(g[0]), int(g[-1]) + 1) for g in np.split(moving, splits) if g.size > 500]


def events(e: np.ndarray, cycles: np.ndarray, thr: float):
    """Onset indices (into e) of ringing events; peaks below 50 Hz and above 100 Hz; the
    high-passed error."""
    lo = butter(4, 50.0, "lowpass", fs=FS, output="sos")
    hi = butter(4, 100.0, "highpass", fs=FS, output="sos")
    breaks = np.flatnonzero(np.diff(cycles) != 1) + 1
    onsets, plo, phi = [], 0.0, 0.0
    hp = np.zeros_like(e)
    start = 0
    for seg in np.split(np.arange(e.size), breaks):
        if seg.size < 500:
            start += seg.size
            continue
        h = sosfiltfilt(hi, e[seg])
        hp[seg] = h
        lw = sosfiltfilt(lo, e[seg])
        edge = 100
        plo = max(plo, float(np.max(np.abs(lw[edge:-edge]))))
        phi = max(phi, float(np.max(np.abs(h[edge:-edge]))))
        over = np.abs(h) > thr
        last = -10**9
        for i in np.flatnonzero(over):
            if i < edge or i >= seg.size - edge:
                continue
            if i - last > 30:
                onsets.append(int(seg[i]))
            last = i
        start += seg.size
    return onsets, plo, phi, hp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trace_dir", type=Path)
    ap.add_argument("--threshold", type=float, default=0.005)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--all", action="store_true", help="every run (fig18 too), not the sine's")
    ap.add_argument("--modes", nargs="+", default=["open_loop", "variable", "inverse_preisach"],
                    help="the demo's run order per repeat (default: --modes variable)")
    args = ap.parse_args(argv)
    act, ctl, sp = (_load(args.trace_dir, n) for n in ("actuator", "controller", "setpoint"))
    an = anomalies(act, ctl, sp)
    kc = grid(ctl["deadline_ns"])
    print("anomalies over the whole trace: " + ", ".join(f"{k} {len(v)}" for k, v in an.items()))
    segs = segments(ctl)
    sine = [s for s in segs if 5000 <= s[1] - s[0] <= 6500
            and 2.8 < np.max(np.abs(ctl["r"][s[0]:s[1]])) < 3.2]
    if args.all:
        sine = segs
    report = []
    totals: Counter = Counter()
    for n, (i0, i1) in enumerate(sine):
        mode = args.modes[n % len(args.modes)]
        sig = "sine" if (2.8 < np.max(np.abs(ctl["r"][i0:i1])) < 3.2) else "fig18"
        e = ctl["r"][i0:i1] - ctl["y"][i0:i1]
        onsets, plo, phi, hp = events(e, ctl["cycle"][i0:i1], args.threshold)
        evs = []
        for o in onsets:
            k0 = int(kc[i0 + o])
            found = sorted((m, kind) for kind, ks in an.items() for m in ks
                           if k0 - 6 <= m <= k0 + 8)
            primary = "none"
            if found:
                first = found[0][0]
                kinds = [kind for m, kind in found if m == first]
                for pref in PRECEDENCE:
                    if pref in kinds:
                        primary = pref
                        break
            totals[(sig, mode, primary)] += 1
            peak = float(np.max(np.abs(hp[max(o - 5, 0):o + 40])))
            evs.append(dict(tick=k0, onset_s=o / FS, primary=primary, peak=peak,
                            anomalies=[(m - k0, kind) for m, kind in found]))
        report.append(dict(run=n, signal=sig, mode=mode, err_low=plo, err_high=phi,
                           events=evs))
        print(f"{sig} run {n} {mode:17s} |e|<50Hz {plo:.4f} |e|>100Hz {phi:.4f}: "
              f"{len(evs)} events: " + "; ".join(
                  f"{ev['onset_s']:.3f}s peak {ev['peak']:.4f} {ev['primary']} "
                  f"{sorted(set(k for _m, k in ev['anomalies']))}" for ev in evs))
    print("primary causes per mode:")
    for (sig, mode, cause), c in sorted(totals.items()):
        print(f"  {sig:6s} {mode:17s} {cause:20s} {c}")
    by: Counter = Counter()
    for (_s, _m, cause), c in totals.items():
        by[cause] += c
    print("primary causes, all runs: " + ", ".join(f"{k} {v}" for k, v in by.most_common()))
    if args.json:
        args.json.write_text(json.dumps(dict(runs=report, anomalies={k: len(v) for k, v in
                                                                    an.items()}), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
