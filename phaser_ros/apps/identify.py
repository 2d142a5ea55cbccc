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
clock: sample ``n`` of the plan is ``u(n / rate)``.  Without a lead
(``--lead-ms 0``, or an actuator without a queue), when a displacement
sample arrives fresh (early enough for a reply to reach the actuator before
its next cycle: within a period minus twice the transport latency floor of
its stamp), the identify node publishes the next excitation sample, stamped
with its excitation time; a stale sample (this process running behind) gets
no reply, and an actuator stall simply pauses the excitation.  Either way
the actuator *holds* its command for a cycle rather than receiving the
excitation late or skipping part of it -- for a rate-independent hysteresis
a hold changes nothing, while a skipped sample near a reversal would change
the memory.

By default (``--lead-ms``, 100 ms, fitted to an actuator queueing commands:
its ``command_queue``, e.g. ``-p command_queue:=512``) the excitation runs on
the actuator's ticks instead: on each displacement
sample every tick up to ``L`` ahead gets its plan sample, stamped inside the
period before that tick (the tick grid from the earliest-stamped probe
samples), and the actuator applies each at its tick. A delivery later than
``L`` is a command the actuator estimates (a departure, as the margin
analysis knows it), never a pause. The record pairs each echo with the
command stamped for its tick (:func:`~phaser_ros.core.actuator_id.pair_samples`
detects the lead). An abort or the end replaces the commands already queued
(same stamps) by the ramp or the rest command.  The lock-in is a least-squares fit of ``1, cos, sin`` (plus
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

Margin runs off the plan
------------------------
For the identification grid (quasistatic: rate-independent hysteresis) a
hold changes nothing; near the resonance it does.  Every *departure* of the
applied command sequence from the plan is found on the actuator's cycle
grid (:func:`phaser_ros.core.actuator_id.command_departures`): a hold, a
skipped command (one overwritten by the next), or a value nobody sent (the
actuator's estimate of a late command); a lost message is none.  A margin
run the design uses must have none, over its segment and the segments of
its run before it (the hysteresis memory carries it on: offline, one
skipped command in the piezo's 120 Hz window at 250 Hz -- 0.0 % lost by the
window count -- turned the written design unstable; one in the 60 Hz segment
moved the 100 Hz phase by 8 deg).  The ROS run therefore checks its record
at the plan's end, holding the actuator at rest, and plays every margin
segment that has no clean measurement again, with its lead-in (from the last
segment of its run with 8 or more samples per period, which wipes the
memory), sampled at the original's phases, up to ``--margin-retries`` rounds
(default 3); the analysis uses each frequency's first clean measurement.
A margin run still off the plan after that refuses the design
(``--max-margin-departures``, default 0).  The plan as played, copies
included, is in the JSON and in the bag's labels.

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

Run ``phaser-ros identify --help``; docs/identify-and-compare.md describes the workflow.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..bag.identification import read_bag, write_bag
from ..core.actuator_id import (MARGIN_REMEDY, ROS_EXTRA_DELAY_S, Identification,
                                IdentificationError, analyse, check, design, fit_model,
                                simulate_plan, summary_dict)
from ..core.excitation import ExcitationPlan, custom_plan, default_plan, round_rate

__all__ = ["format_report", "make_plots", "main"]

#: the default lead (ms) of the commands sent ahead, fitted to the actuator's queue: longer
#: than this process's stalls on a loaded 2-core machine (20 ms was not, beside bench loop)
AUTO_LEAD_MS = 100.0


# ---------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------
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
    if ident.plan.of_kind("margin"):
        again = checks.get("margin_remeasured") or []
        lines.append(f"  margin runs: {checks.get('margin_departures', 0)} departures from the "
                     "plan in the runs used"
                     + ("; re-measured " + ", ".join(f"A={a:g} f={f:g} Hz" for a, f in again)
                        if again else ""))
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
    # one declaration list (~95 lines): every option of `phaser-ros identify --help`, in order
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
    des.add_argument("--max-margin-departures", type=int, default=0, metavar="N",
                     help="refuse when a margin run the design uses departed from the plan "
                          "(a held, skipped or actuator-estimated command) more than N times "
                          "(default 0)")
    des.add_argument("--max-uncertain-percent", type=float, default=5.0,
                     help="refuse when more inferred pairs than this are uncertain (no echo)")
    des.add_argument("--no-design", action="store_true",
                     help="identify and check only: report and --json without a design "
                          "(the design search takes about a minute per preset)")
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
    mc = p.add_argument_group("multi-channel actuator (multi_actuator; docs/multichannel.md)")
    mc.add_argument("--channel", nargs="+", metavar="NAME",
                    help="identify these channels of the multi-channel actuator in turn, the "
                         "others held at their safe_command ('all': every channel), and write "
                         "one multi_controller parameter file (--out; a channel's JSON beside "
                         "it as OUT.<name>.identification.json)")
    mc.add_argument("--actuator-node", default=None, metavar="NODE",
                    help="the actuator node whose parameters are read: with --channel its "
                         "channels, presets, rate and safe commands (default multi_actuator); "
                         "for the lead its command_queue (default actuator)")
    p.add_argument("--lead-ms", type=float, default=None, metavar="MS",
                   help="send each command this far ahead of the actuator tick it is stamped "
                        "for, the excitation on the actuator's ticks (the actuator must queue "
                        "them: command_queue); 0: reply to each displacement sample, the "
                        f"excitation pausing while a reply is late; default: {AUTO_LEAD_MS:g} "
                        "ms if the actuator queues enough (command_queue:=512), the most its "
                        "queue holds if less, 0 if it has none")
    p.add_argument("--rt-priority", type=int, default=0, metavar="P",
                   help="ROS run: ask for SCHED_FIFO priority P for this process (0 = normal); "
                        "cuts late commands on a loaded machine, needs the privilege")
    p.add_argument("--margin-retries", type=int, default=3, metavar="N",
                   help="ROS run: play margin runs that departed from the plan again, after a "
                        "pause at rest, up to N rounds (default 3; 0 = never)")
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
    from ..core.transducer import PRESETS
    from ..ros.runtime import make_executor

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
    fs = round_rate(1e9 / float(np.median(np.diff(st))))
    return (frame if frame in PRESETS else None), fs


def _build_plan(args, preset: str | None, fs: float | None) -> ExcitationPlan:
    from ..core.transducer import PRESETS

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


def _margin_kwargs(plan: ExcitationPlan) -> dict[str, Any]:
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


def read_params_yaml(path: str, option: str = "--params-file") -> dict:
    """The mapping in ROS 2 parameter file ``path``; ``ValueError`` (naming ``option``) if it
    does not read as YAML or is not a mapping."""
    import yaml

    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"{option} {path}: {exc}") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{option} {path}: not a ROS 2 parameter file")
    return doc


def _read_params_file(path: str):
    """The controller configuration in a ``--params-file`` the controller node takes."""
    from ..core.design import ControllerConfig

    doc = read_params_yaml(path)
    try:
        return ControllerConfig.from_ros_params(doc)
    except ValueError as exc:
        raise ValueError(f"--params-file {path}: {exc}") from None


class _Exit(Exception):
    """Stop ``main`` with exit ``code`` after printing ``message`` (one line, stderr)."""

    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def _plan_from_bag(args) -> tuple[str | None, ExcitationPlan, Any]:
    """``--from-bag``: the plan the bag's labels describe, and its record."""
    from ..bag.io import BagError
    from ..core.transducer import PRESETS

    try:
        seg_plan, record, frame, notes = read_bag(args.from_bag, args.command_topic,
                                                  args.displacement_topic, args.applied_topic)
    except BagError as exc:
        raise _Exit(2, str(exc)) from None
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    preset = args.preset or (frame if frame in PRESETS else None)
    base = _build_plan(args, preset, seg_plan.fs_hz) if (preset or args.band_hz) else None
    band = tuple(args.band_hz) if args.band_hz else (base.band_hz if base else None)
    if band is None:
        raise _Exit(2, "--band-hz is required (the bag names no preset)")
    plan = ExcitationPlan(seg_plan.fs_hz, seg_plan.segments, band, preset,
                          dict(base.design) if base else {})
    return preset, plan, record


def _check_amplitude_limit(args, preset: str | None, plan: ExcitationPlan) -> None:
    """Refuse a plan above ``--max-amplitude`` (or the command/preset limit)."""
    from ..core.transducer import PRESETS

    limit = args.max_amplitude
    if limit is None:
        limit = args.command_limit or (PRESETS[preset].command_limit if preset else None)
        if limit is None:
            raise _Exit(2, "--max-amplitude (or --command-limit) is required for an unknown "
                           "actuator")
    if plan.max_amplitude > limit * (1 + 1e-12):
        raise _Exit(2, f"the plan reaches {plan.max_amplitude:g}, above the amplitude limit "
                       f"{limit:g}; refusing (lower the amplitudes or raise --max-amplitude)")


def _run_on_ros(args, preset: str | None, plan: ExcitationPlan, channel: int | None = None,
                channel_rest=(), channel_name: str = ""):
    """Excite the actuator over ROS 2 (SIGTERM stops it like Ctrl-C).

    Returns ``(plan as played, record)``: margin runs re-measured after a
    departure from the plan are appended to it.  With ``channel`` (an index,
    ``channel_rest`` every channel's rest value): that channel of a
    multi-channel actuator; ``--save-bag`` then writes ``SAVE_BAG/<name>``
    with the channel's samples as ``StampedScalar`` on ``<name>/command``,
    ``<name>/displacement`` and ``<name>/command_applied``.
    """
    import signal

    from ..ros.identifier import RosIdentifier, format_hms

    if args.rt_priority > 0:
        from ..ros.runtime import realtime_process

        print(f"identify: {realtime_process(args.rt_priority)}", file=sys.stderr)
    print(f"identify: {preset or 'unknown'} actuator at {plan.fs_hz:g} Hz, "
          f"{len(plan.segments)} segments, {format_hms(plan.duration_s)} of excitation "
          f"(max amplitude {plan.max_amplitude:g})", file=sys.stderr)
    lead = _lead_ticks(args, plan) if channel is None else 0
    runner = RosIdentifier(plan, args.command_topic, args.displacement_topic,
                           args.applied_topic, max_displacement=args.max_displacement,
                           rest_command=args.rest_command, ramp_s=args.ramp_s,
                           stall_timeout_s=args.stall_timeout_s,
                           discovery_timeout_s=args.discovery_timeout_s,
                           progress=not args.no_progress,
                           margin_retries=args.margin_retries, channel=channel,
                           channel_rest=channel_rest, lead_ticks=lead)

    def _terminate(signum, frame):  # SIGTERM: the same clean stop as Ctrl-C
        raise KeyboardInterrupt

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        try:
            record = runner.run()
        finally:  # also after an abort: the bag shows what happened
            if args.save_bag and channel is None:
                write_bag(args.save_bag, runner.sent, runner.disp, runner.applied,
                          runner.labels, runner.topics, runner.frame_id)
                print(f"wrote {args.save_bag}", file=sys.stderr)
            elif args.save_bag:
                bag = Path(args.save_bag) / channel_name
                bag.parent.mkdir(parents=True, exist_ok=True)
                write_bag(str(bag), runner.sent, runner.disp, runner.applied, runner.labels,
                          [f"{channel_name}/{t.rsplit('/', 1)[-1]}" for t in runner.topics],
                          preset or "")
                print(f"wrote {bag}", file=sys.stderr)
        return runner.plan, record  # the plan as played: with its re-measured margin runs
    except IdentificationError as exc:
        raise _Exit(3 if runner.abort_reason else 2, str(exc)) from None
    except KeyboardInterrupt:  # before the plan started: nothing moved yet
        raise _Exit(3, "interrupted before the run; the actuator was sent the rest "
                       "command") from None
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


def _lead_ticks(args, plan: ExcitationPlan) -> int:
    """The lead in actuator ticks. With a lead the actuator must queue ``2 * lead + 8``
    commands (the lead, a burst after a stall, a margin: its ``command_queue``, read from
    ``--actuator-node``). An explicit ``--lead-ms`` it cannot queue is refused; the default
    (``AUTO_LEAD_MS``) is fitted to the queue, or 0 (a reply to each sample) without one.
    Sets ``args.lead_used_ms``."""
    auto = args.lead_ms is None
    lead_ms = AUTO_LEAD_MS if auto else args.lead_ms
    args.lead_used_ms = 0.0
    if not lead_ms:
        return 0
    from ..apps.identify_channels import read_parameters

    lead = max(1, int(round(lead_ms * 1e-3 * plan.fs_hz)))
    need = 2 * lead + 8
    node = args.actuator_node or "actuator"
    try:
        q = read_parameters(node, ["command_queue"], args.discovery_timeout_s)["command_queue"]
    except IdentificationError as exc:
        if not auto:
            raise _Exit(2, f"--lead-ms: {exc}") from None
        q, why = None, str(exc)
    else:
        why = f"{node} has command_queue {q!r}"
    if not isinstance(q, int) or q < need:
        fitted = (q - 8) // 2 if isinstance(q, int) else 0
        if not auto:
            raise _Exit(2, f"--lead-ms {lead_ms:g} ({lead} ticks at {plan.fs_hz:g} Hz) needs an "
                           f"actuator that queues at least {need} commands; {why} (start it "
                           f"with -p command_queue:={max(64, need)})")
        if fitted < 1:
            print(f"identify: commands not sent ahead ({why}): a reply to each displacement "
                  "sample, the excitation pausing while a reply is late; on a loaded or "
                  "ordinary machine at 1 kHz start the actuator with "
                  "-p command_queue:=512", file=sys.stderr)
            return 0
        lead = fitted
    args.lead_used_ms = lead * 1e3 / plan.fs_hz
    print(f"identify: commands sent {lead} ticks ({args.lead_used_ms:g} ms) ahead; {node} "
          f"queues {q}", file=sys.stderr)
    return lead


def _acquire(args) -> tuple[str | None, ExcitationPlan, Any]:
    """The plan and its record, from a bag, offline, or over ROS."""
    from ..core.transducer import make_transducer

    if args.from_bag:
        return _plan_from_bag(args)
    if args.offline:
        preset = args.offline
        plan = _build_plan(args, preset, None)
        _check_amplitude_limit(args, preset, plan)
        return preset, plan, simulate_plan(make_transducer(preset, fs_hz=plan.fs_hz), plan)
    preset, fs = _detect_preset(args, args.command_topic, args.displacement_topic)
    preset = args.preset or preset
    plan = _build_plan(args, preset, args.rate_hz or fs)
    _check_amplitude_limit(args, preset, plan)
    played, record = _run_on_ros(args, preset, plan)
    return preset, played, record


def _design(args, ident, checks: dict, preset: str | None, json_out: str | None):
    """The model fit and the design for a consistent identification: ``(config, model)``.

    A failed design turns ``checks`` not ok, with the reason.
    """
    config = model = None
    mode = args.mode if args.mode is not None else (ident.plan.design.get("mode") or "auto")
    try:
        model = fit_model(ident, tuple(checks["quasistatic_hz"]))
    except (ValueError, IdentificationError) as exc:
        print(f"note: no Preisach model fitted ({exc}); the loop is chosen in the "
              "frequency domain and no inverse_preisach mode is designed", file=sys.stderr)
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
            "identified_by": f"phaser-ros identify ({ident.record.source})",
            "preset": preset or "unknown"})
    return config, model


def _margin_remedy(args) -> str:
    """The one remedy a margin refusal names, for how this run was made."""
    if args.from_bag:
        return ("record the run again with the commands sent ahead (identify's default lead, "
                "the actuator at command_queue:=512)")
    if getattr(args, "lead_used_ms", 0.0) > 0 or args.rt_priority > 0:
        return (f"rerun with more --margin-retries (this run: {args.margin_retries}) or at a "
                "lower --rate-hz")
    return MARGIN_REMEDY


def _checks(args, ident, plan: ExcitationPlan, preset: str | None) -> dict:
    """:func:`~phaser_ros.core.actuator_id.check` with the command line's limits."""
    from ..core.transducer import PRESETS

    nominal = args.nominal_amplitude or plan.design.get("nominal_amplitude") or (
        PRESETS[preset].nominal_amplitude if preset else None)
    return check(ident, flat_tol_deg=args.flat_tol_deg, max_drop_percent=args.max_drop_percent,
                 max_phase_std_deg=args.max_phase_std_deg, nominal_amplitude=nominal,
                 max_uncertain_percent=args.max_uncertain_percent,
                 min_margin_fraction=None if args.allow_extrapolated_margins else 0.3,
                 max_margin_departures=args.max_margin_departures,
                 margin_remedy=_margin_remedy(args))


def _conclude(args, ident, checks: dict, preset: str | None, json_path: str | None,
              plots: str | None):
    """Design (unless refused or ``--no-design``), report, JSON, plots; the config.

    Returns the design, or None when refused (the reasons printed; with
    ``--no-design`` an accepted identification returns True instead).
    """
    config = model = None
    if checks["ok"] and not args.no_design:
        config, model = _design(args, ident, checks, preset, json_path)
    print(format_report(ident, checks, config))
    if json_path:
        with open(json_path, "w", encoding="utf-8") as fh:
            json.dump(summary_dict(ident, checks, config, model), fh, indent=1)
        print(f"wrote {json_path}")
    if plots:
        for path in make_plots(ident, checks, plots, config):
            print(f"wrote {path}")
    if not checks["ok"]:
        print("phaser-ros identify: no design written: " + "; ".join(checks["problems"]),
              file=sys.stderr)
        return None
    return True if config is None else config


def main(argv: list[str] | None = None) -> int:
    """``phaser-ros identify ...`` (see ``--help``); exit 0 on a written design.

    Exit status: 0 design written; 1 data refused (the reasons are printed);
    2 bad arguments, no actuator, unreadable bag; 3 aborted run (safety,
    interrupt), the actuator returned to rest.
    """
    args = _parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    if args.max_margin_departures < 0 or args.margin_retries < 0:
        print("phaser-ros identify: --max-margin-departures and --margin-retries must be >= 0",
              file=sys.stderr)
        return 2
    if args.no_design and args.out:
        print("phaser-ros identify: --out writes a design; leave it out with --no-design",
              file=sys.stderr)
        return 2
    if args.lead_ms is not None and not (math.isfinite(args.lead_ms)
                                         and 0.0 <= args.lead_ms <= 1000.0):
        print(f"phaser-ros identify: --lead-ms must be in [0, 1000], got {args.lead_ms!r}",
              file=sys.stderr)
        return 2
    if args.channel:
        if args.lead_ms:  # the default (None): no lead for the channels
            print("phaser-ros identify: --lead-ms is for a single-channel actuator (the "
                  "multi_actuator has no command_queue)", file=sys.stderr)
            return 2
        from .identify_channels import identify_channels

        return identify_channels(args)
    t_start = time.monotonic()
    try:
        if args.params_file:
            base_cfg = _read_params_file(args.params_file)
            if args.command_limit is None:
                args.command_limit = min(abs(base_cfg.command_min), abs(base_cfg.command_max))
            if args.rate_hz is None:
                args.rate_hz = base_cfg.rate_hz
        preset, plan, record = _acquire(args)
        try:
            ident = analyse(record, plan)
        except IdentificationError as exc:
            raise _Exit(1, f"refused: {exc}") from None
    except _Exit as stop:
        print(f"phaser-ros identify: {stop}", file=sys.stderr)
        return stop.code
    except (IdentificationError, ValueError) as exc:
        print(f"phaser-ros identify: {exc}", file=sys.stderr)
        return 2
    checks = _checks(args, ident, plan, preset)
    json_path = args.json or (str(Path(args.out).with_suffix(".identification.json"))
                              if args.out else None)
    config = _conclude(args, ident, checks, preset, json_path, args.plots)
    if config is None:
        return 1
    if args.out:  # (not with --no-design)
        config.write_yaml(args.out)
        print(f"wrote {args.out} (use: --ros-args --params-file {args.out})")
    print(f"runtime {time.monotonic() - t_start:.1f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
