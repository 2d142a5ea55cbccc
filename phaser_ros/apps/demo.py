"""``phaser-ros demo``: the closed loop over DDS -- how much hysteresis each mode leaves.

Starts the actuator (piezo preset), controller, monitor and setpoint nodes as
four separate processes on a private ROS graph and drives the loop with the
paper's Fig. 18 signal (decreasing amplitude, increasing frequency, held as
stepped plateaus) and with a sine.  By default it runs, on both signals, the
three modes that tell the story, once each:

* ``open_loop`` -- the same feed-forward, loop gain 0: the hysteresis to remove;
* ``variable`` -- the paper's variable phaser in closed loop;
* the design's **recommended** mode (``inverse_preisach`` for the shipped
  piezo design).

``--full`` runs every phaser mode (``gain_only``, ``fixed``, ``variable``)
beside those, two runs each (``--repeats`` changes either).  Modes are
switched live through the controller's parameter service (the plant,
controller and monitor are reset before each run).  The demo prints a table
of the monitor's L, M and lag per (signal, mode) -- read from the
``hysteresis_metrics`` topic, not computed here -- saves one figure per
signal in ``out/`` (the open loop's error loop apart, one panel per
closed-loop mode with its M, and for Fig. 18 the error over time) and exits
0 when, for every signal, each closed-loop mode's M is at least 10x below
the open loop's and the recommended mode is the best or tied with the best
within the spread (1 otherwise).

The recommended mode is the design procedure's (``recommended_mode`` of the
identification JSON beside the controller's parameter file --
``config/piezo.identification.json`` for the shipped design, which
``tools/make_configs.py`` writes and checks, ``<out>.identification.json``
for a file written by ``phaser-ros identify``); the inverse modes need the
model in that JSON: the demo passes it to the controller as ``model_file``.
Without such a JSON the recommended mode is the controller's configured
``mode``.

Order and spread: the runs go repeat by repeat, and within a repeat mode by
mode (both signals after one switch: a live switch designs the controller in
a worker process, 2-15 s on a loaded machine), so repeats of a mode are
interleaved with the other modes.  M is the mean over the repeats; the
spread is the larger of the per-loop standard deviation of M within a
plateau (averaged over the plateaus like M itself) and, with two or more
repeats, the standard deviation of the repeats' M (a shared machine moves a
whole run's M, not just one loop's); "tied" means the two M differ by less
than the sum of their spreads.

Summary per run (eq. 22 of the paper): the mean over the signal's plateaus
of the mean over each plateau's loops. A loop is assigned to the plateau
whose reference amplitude it has (within 2 %); the loops that span two
plateaus of the Fig. 18 signal (max of one amplitude, min of the next) are
transitions, not hysteresis measurements: they are counted and listed in the
JSON but left out of the summary.

Scheduling: the node processes ask for ``SCHED_FIFO`` (``--rt-priority`` P,
default 10, through ``PHASER_ROS_RT_PRIORITY``) so that other work on the
machine does not preempt the 1 kHz loops. The three loops of the real-time
chain -- setpoint, actuator, controller -- run their loop threads above every
other thread of the graph (``rt_priority`` P + 10; the controller's executor
P + 9), their middleware threads at P, and the monitor, a consumer of
buffered ``controller_state``, below them at P - 5. Measured
(strong loop, sine, 20 s): with everything at one priority, a monitor thread
busy on one core and a loop on the other kept the setpoint loop or the
controller's middleware receive thread waiting past a deadline -- a
reference sample or a displacement that missed its period (165-381 cycles
in 20 000), each an error step the loop gain turns into a kick that rings
the piezo's 200 Hz resonance; with the setpoint below the loops it missed
1218. Without the privilege the nodes log the refusal and run normally.
The setpoint node publishes ``setpoint_stamped``, each sample stamped with
its instant two periods ahead, so a sample late in transit still reaches
the controller before its period (the unstamped ``setpoint`` cannot be
told from the previous period's; a miss was the largest remaining source
of error above 100 Hz).

Environment of the child processes: a copy of this one, with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless set, a random free
``ROS_DOMAIN_ID`` unless set, and the ROS wheels' bootstrap variables
(``_ROS_WHEELS_BOOTSTRAP_COMPLETE``, ``LD_LIBRARY_PATH``) kept together or
dropped together.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from phaser_ros.jsonable import jsonable
from phaser_ros.ros import processes
from phaser_ros.ros.processes import NodeProcess, node_command, spawn
from phaser_ros.ros.stamps import stamp_to_ns

__all__ = ["main", "child_env", "SIGNALS", "MODES"]

MODES = ("gain_only", "fixed", "variable")
#: the open-loop reference run: the same feed-forward, loop gain 0
OPEN_LOOP = "open_loop"
_SWAP_LINE = "controller for parameters"  # the controller's "new ... in force" log line
#: each closed-loop mode must reduce M at least this much against the open loop
REDUCTION = 10.0
#: runs per (signal, mode): by default, and with ``--full`` (see the module docstring)
REPEATS = 1
FULL_REPEATS = 2
#: the closed-loop modes besides the recommended one: by default, and with ``--full``
DEFAULT_MODES = ("variable",)
#: the error of the closed loops in the figures is drawn low-passed here (Hz, zero-phase;
#: the raw error faint behind): late samples ring the piezo's 200 Hz resonance
PLOT_LOWPASS_HZ = 20.0
#: timeout of each service call to the nodes (s): on two cores shared by many jobs a call
#: to a node took over 10 s to be answered
SERVICE_TIMEOUT_S = 30.0

#: setpoint-node parameters of each signal (output units, Hz)
SIGNALS = {
    # decreasing amplitude (1:7), increasing frequency over the design's operating
    # range (0.5 .. 2 Hz, as phaser-ros reproduce), three whole loops per plateau
    "fig18": dict(kind="fig18", amplitudes=[4.2, 3.0, 2.0, 1.2, 0.6],
                  frequencies_hz=[0.5, 0.707, 1.0, 1.414, 2.0], periods_per_plateau=3,
                  offset=0.0, repeat=False),
    "sine": dict(kind="sine", amplitude=3.0, frequency_hz=1.0, offset=0.0, phase_deg=0.0),
}
SINE_LOOPS = 5
#: what ``--record`` records: enough to replay into a monitor and to analyse
#: offline (the 1 kHz command/displacement pair is left out: a Python recorder
#: on two loaded cores would fall behind four topics at 1 kHz)
RECORD_TOPICS = ("/controller_state", "/hysteresis_metrics", "/diagnostics",
                 "/parameter_events")


def child_env(base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for the node processes (see the module docstring): the user's domain and
    discovery range if set, else a random free domain and localhost discovery."""
    return processes.child_env(None, base=base)


#: a loop belongs to a plateau when its amplitude is within this fraction of
#: the plateau's; loops spanning two plateaus (the transitions) are not
#: hysteresis measurements and are excluded from the summary
PLATEAU_TOLERANCE = 0.02

#: the timing error budget's bands (Hz): the tracking error's content below LOW
#: (the loop's job) against above HIGH (what skipped cycles and late samples ring)
ERROR_BAND_LOW_HZ = 50.0
ERROR_BAND_HIGH_HZ = 100.0


def error_band_peaks(r, y, fs_hz: float, cycles=None) -> tuple[float, float]:
    """Peak |r - y| below ``ERROR_BAND_LOW_HZ`` and above ``ERROR_BAND_HIGH_HZ`` (output units).

    Zero-phase 4th-order Butterworth low-pass / high-pass (``sosfiltfilt``)
    of the tracking error sampled at ``fs_hz`` (the controller's
    ``controller_state`` samples, one per cycle). With ``cycles`` (each
    sample's cycle counter) the error is filtered per stretch of consecutive
    cycles: samples the recorder missed would otherwise join two instants
    apart as one step, a high-frequency error the loop never had. The first
    and last 0.1 s of each stretch are left out (filter transients), and
    stretches shorter than 0.5 s. NaN, NaN if no stretch is left.
    """
    import numpy as np
    from scipy.signal import butter, sosfiltfilt

    if not fs_hz > 2 * ERROR_BAND_HIGH_HZ:
        raise ValueError(f"fs_hz {fs_hz!r} must exceed {2 * ERROR_BAND_HIGH_HZ:g} Hz")
    e = np.asarray(r, dtype=float) - np.asarray(y, dtype=float)
    ok = np.isfinite(e)
    if cycles is None:
        c = np.cumsum(ok)  # the finite samples taken as consecutive
    else:
        c = np.asarray(cycles, dtype=np.int64)
        if c.shape != e.shape:
            raise ValueError(f"cycles has shape {c.shape}, the error {e.shape}")
    e, c = e[ok], c[ok]
    breaks = np.flatnonzero(np.diff(c) != 1) + 1
    edge = int(0.1 * fs_hz)
    lo_sos = butter(4, ERROR_BAND_LOW_HZ, "lowpass", fs=fs_hz, output="sos")
    hi_sos = butter(4, ERROR_BAND_HIGH_HZ, "highpass", fs=fs_hz, output="sos")
    peaks = [(float(np.max(np.abs(sosfiltfilt(lo_sos, seg)[edge:-edge]))),
              float(np.max(np.abs(sosfiltfilt(hi_sos, seg)[edge:-edge]))))
             for seg in np.split(e, breaks) if seg.size >= int(0.5 * fs_hz)]
    if not peaks:
        return math.nan, math.nan
    return max(p[0] for p in peaks), max(p[1] for p in peaks)


@dataclass
class Run:
    """One (signal, mode) run and what the demo received during it."""

    signal: str
    mode: str
    repeat: int = 0  # 0 .. --repeats - 1
    plateaus: tuple = ()  # reference amplitudes of the signal's plateaus
    metrics: list = field(default_factory=list)  # HysteresisMetrics messages
    r: list = field(default_factory=list)
    y: list = field(default_factory=list)
    cycles: list = field(default_factory=list)  # controller cycle of each (r, y) sample
    duration_s: float = 0.0

    def plateau_of(self, m) -> int | None:
        """Index of the plateau whose amplitude the loop has, None for a transition loop."""
        for j, a in enumerate(self.plateaus):
            if abs(m.amplitude - a) <= PLATEAU_TOLERANCE * a:
                return j
        return None

    def row(self) -> dict:
        """Summary: eq. 22 mean over the plateaus of the per-plateau mean (L, M, lag)."""
        groups: dict[int, list] = {}
        for m in self.metrics:
            j = self.plateau_of(m)
            if j is not None:
                groups.setdefault(j, []).append(m)

        def summary(attr):
            if not groups:
                return math.nan
            return float(sum(sum(getattr(m, attr) for m in g) / len(g)
                             for g in groups.values()) / len(groups))

        used = sum(len(g) for g in groups.values())
        err_low, err_high = error_band_peaks(self.r, self.y, 1000.0,
                                             self.cycles if self.cycles else None)
        missed = (int(self.cycles[-1] - self.cycles[0] + 1 - len(self.cycles))
                  if self.cycles else 0)

        def spread(g):
            vals = [m.average_measure for m in g]
            mu = sum(vals) / len(vals)
            return math.sqrt(sum((v - mu) ** 2 for v in vals) / (len(vals) - 1)) \
                if len(vals) > 1 else math.nan

        sp = [spread(g) for g in groups.values() if len(g) > 1]
        return dict(signal=self.signal, mode=self.mode, repeat=self.repeat, loops=used,
                    error_peak_below_50hz=err_low, error_peak_above_100hz=err_high,
                    states_missed=missed,
                    M_spread=float(sum(sp) / len(sp)) if sp else math.nan,
                    transition_loops=len(self.metrics) - used, plateaus=len(groups),
                    L=summary("arc_length"), M=summary("average_measure"),
                    M_normalized=summary("average_measure_normalized"),
                    lag_deg=summary("lag_deg"), duration_s=self.duration_s,
                    per_loop=[dict(index=int(m.loop_index), plateau=self.plateau_of(m),
                                   L=m.arc_length, M=m.average_measure,
                                   M_normalized=m.average_measure_normalized,
                                   amplitude=m.amplitude, period_s=m.period_s,
                                   lag_deg=m.lag_deg) for m in self.metrics])


def combine(rows: list[dict]) -> list[dict]:
    """One row per (signal, mode) from the repeats' rows (see the module docstring).

    ``M``, ``L``, ``M_normalized``, ``lag_deg`` and the error peaks are the
    means over the repeats, ``loops`` the sum; ``M_runs`` lists each
    repeat's M, ``M_spread_loops`` is the mean per-loop spread,
    ``M_spread_runs`` the standard deviation of ``M_runs`` (NaN for one
    repeat) and ``M_spread`` the larger of the two; ``per_loop`` holds every
    repeat's loops with their ``repeat``.
    """
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["signal"], r["mode"]), []).append(r)
    out = []
    for (sig, mode), rs in groups.items():
        def mean(key, rs=rs):
            vals = [r[key] for r in rs if math.isfinite(r[key])]
            return float(sum(vals) / len(vals)) if vals else math.nan

        ms = [r["M"] for r in rs]
        runs_sd = math.nan
        if len(ms) > 1 and all(math.isfinite(v) for v in ms):
            mu = sum(ms) / len(ms)
            runs_sd = math.sqrt(sum((v - mu) ** 2 for v in ms) / (len(ms) - 1))
        loops_sd = mean("M_spread")
        both = [v for v in (loops_sd, runs_sd) if math.isfinite(v)]
        out.append(dict(
            signal=sig, mode=mode, repeats=len(rs), loops=sum(r["loops"] for r in rs),
            transition_loops=sum(r["transition_loops"] for r in rs),
            plateaus=max(r["plateaus"] for r in rs),
            L=mean("L"), M=mean("M"), M_normalized=mean("M_normalized"), lag_deg=mean("lag_deg"),
            error_peak_below_50hz=mean("error_peak_below_50hz"),
            error_peak_above_100hz=mean("error_peak_above_100hz"),
            states_missed=sum(r.get("states_missed", 0) for r in rs),
            M_runs=ms, M_spread_loops=loops_sd, M_spread_runs=runs_sd,
            M_spread=max(both) if both else math.nan,
            duration_s=sum(r["duration_s"] for r in rs),
            per_loop=[dict(lp, repeat=r["repeat"]) for r in rs for lp in r["per_loop"]]))
    return out


def model_side_file(params_file: str | None) -> Path | None:
    """The identification JSON that goes with the controller's parameter file, if any.

    ``<params_file stem>.identification.json`` beside a given file (what
    ``phaser-ros identify --out X.yaml`` writes); without one the shipped
    ``config/piezo.identification.json`` (``phaser_ros.ros.defaults.MODEL_FILE``,
    written and checked by ``tools/make_configs.py``), looked up in the source
    tree, then in the install's ``share/phaser_ros``.
    """
    if params_file:
        side = Path(params_file).with_suffix(".identification.json")
        return side if side.is_file() else None
    import phaser_ros
    from phaser_ros.ros import defaults

    rel = getattr(defaults, "MODEL_FILE", "")
    if not rel:
        return None
    for base in (Path(phaser_ros.__file__).resolve().parent.parent,
                 Path(sys.prefix) / "share" / "phaser_ros"):
        if (base / rel).is_file():
            return base / rel
    return None


def recommended_from(side: Path | None) -> str | None:
    """The design's ``recommended_mode`` from an identification JSON (None: not given)."""
    if side is None:
        return None
    try:
        data = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    mode = (data.get("design_notes") or {}).get("recommended_mode")
    return mode if isinstance(mode, str) and mode else None


def verdict(rows: list[dict], recommended: str) -> tuple[bool, list[str]]:
    """Pass/fail per signal (see the module docstring) and the lines that say why."""
    ok, lines = True, []
    for sig in dict.fromkeys(r["signal"] for r in rows):
        by = {r["mode"]: r for r in rows if r["signal"] == sig}
        ol = by.get(OPEN_LOOP, {}).get("M", math.nan)
        closed = {m: r for m, r in by.items() if m != OPEN_LOOP}
        weak = [m for m, r in closed.items() if not r["M"] * REDUCTION <= ol]
        best = min(closed, key=lambda m: closed[m]["M"])
        rec = closed.get(recommended)

        def sp(r):
            return r["M_spread"] if math.isfinite(r["M_spread"]) else 0.0

        tied = rec is not None and (recommended == best or rec["M"] - closed[best]["M"]
                                    <= sp(rec) + sp(closed[best]))
        ok &= not weak and tied
        lines.append(
            f"{sig}: every closed-loop mode >= {REDUCTION:g}x below the open loop (M {ol:.5f}): "
            + ("yes" if not weak else f"NO ({', '.join(weak)})")
            + f"; recommended {recommended} "
            + (f"M {rec['M']:.5f} +- {sp(rec):.5f}" if rec else "not run")
            + f", best {best} M {closed[best]['M']:.5f} +- {sp(closed[best]):.5f}: "
            + ("best or tied within the spread" if tied else "NOT best"))
    return ok, lines


def _parse(argv):
    ap = argparse.ArgumentParser(prog="phaser-ros demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", metavar="FILE", help="write runs and controller_rate_hz as JSON")
    ap.add_argument("--out", metavar="DIR", default="out", help="directory for plots and logs")
    ap.add_argument("--no-plots", action="store_true", help="skip the loop plots")
    ap.add_argument("--rt-priority", type=int, default=10, metavar="N",
                    help="ask SCHED_FIFO priority N for the node processes (default "
                         "%(default)s; without the privilege they run normally; 0: never)")
    ap.add_argument("--params-file", metavar="YAML",
                    help="controller --params-file (e.g. written by 'phaser-ros identify' for "
                         "the piezo preset); the demo still switches the mode itself")
    ap.add_argument("--startup-timeout", type=float, default=60.0, metavar="S",
                    help="seconds to wait for the four nodes")
    ap.add_argument("--full", action="store_true",
                    help=f"every phaser mode ({', '.join(MODES)}) besides the open loop and the "
                         f"recommended mode, {FULL_REPEATS} runs each (default: "
                         f"{', '.join(DEFAULT_MODES)} and the recommended mode, {REPEATS} run)")
    ap.add_argument("--repeats", type=int, default=None, metavar="N",
                    help=f"runs per (signal, mode), interleaved (default {REPEATS}, "
                         f"{FULL_REPEATS} with --full); the spread includes the variation "
                         "between them")
    ap.add_argument("--modes", nargs="+", default=None, metavar="MODE",
                    help="closed-loop modes to run besides the open loop and the recommended "
                         f"mode (default: {' '.join(DEFAULT_MODES)}; --full: {' '.join(MODES)})")
    ap.add_argument("--setpoint-topic", choices=("setpoint_stamped", "setpoint"),
                    default="setpoint_stamped",
                    help="how the setpoint node feeds the controller: samples stamped two "
                         "periods ahead (default) or the unstamped std_msgs/Float64 setpoint")
    ap.add_argument("--actuator-param", action="append", default=[], metavar="NAME:=VALUE",
                    help="an actuator node parameter (repeatable), e.g. noise_std:=0.001 or "
                         "command_timeout_s:=0.2")
    ap.add_argument("--record", metavar="BAG",
                    help="record the run to the rosbag2 directory BAG (MCAP) with "
                         "'phaser-ros record' in a child process: " + " ".join(RECORD_TOPICS))
    args = ap.parse_args(argv)
    if args.modes is None:
        args.modes = list(MODES if args.full else DEFAULT_MODES)
    if args.repeats is None:
        args.repeats = FULL_REPEATS if args.full else REPEATS
    return args


class _Graph:
    """The four node processes."""

    NODES = ("actuator", "controller", "monitor", "setpoint")

    def __init__(self, env: dict, log_dir: Path) -> None:
        self.env = env
        self.log_dir = log_dir
        self.procs: dict[str, NodeProcess] = {}
        self.logs: dict[str, Path] = {}

    def start(self, rt_priority: int = 0, params_file: str | None = None,
              controller_args: tuple = (), stamped: bool = True,
              actuator_args: tuple = ()) -> None:
        rt = []
        ctl_file = ["--params-file", str(params_file)] if params_file else []
        ctl_file += list(controller_args)
        envs = {name: self.env for name in self.NODES}
        if rt_priority > 0:
            envs = {name: dict(self.env, PHASER_ROS_RT_PRIORITY=str(rt_priority))
                    for name in self.NODES}
            # the monitor below the real-time chain, its loop threads above (module docstring)
            envs["monitor"]["PHASER_ROS_RT_PRIORITY"] = str(max(rt_priority - 5, 1))
            rt = ["-p", f"rt_priority:={min(rt_priority + 10, 99)}"]
        args = {
            "actuator": ["-p", "preset:=piezo", *actuator_args, *rt],
            "controller": [*ctl_file, *rt],  # its configured mode is the recommended one
            "monitor": [],
            # stamped two periods ahead: no cycle runs on the previous period's reference
            "setpoint": ["-p", "start_signal:=false", "-p",
                         f"stamped:={'true' if stamped else 'false'}", *rt],
        }
        for name in self.NODES:
            self.logs[name] = self.log_dir / f"{name}.log"
            self.procs[name] = spawn(name, node_command(name, ["--ros-args", *args[name]]),
                                     envs[name], self.logs[name])

    def check_alive(self) -> None:
        for name, p in self.procs.items():
            if not p.alive():
                raise RuntimeError(f"node {name} exited with {p.proc.returncode}:\n"
                                   f"{p.output()[-2000:]}")

    def stop(self, timeout_s: float = 30.0) -> dict[str, int]:
        for p in self.procs.values():  # all at once, then wait for each
            p.interrupt()
        return {name: p.stop(timeout_s) for name, p in self.procs.items()}

    def log_lines(self, name: str, needle: str) -> list[str]:
        try:
            text = self.logs[name].read_text(errors="replace")
        except FileNotFoundError:
            return []
        return [ln.split("]: ", 1)[-1] for ln in text.splitlines() if needle in ln]


class _Recorder:
    """``phaser-ros record BAG --topics ...`` as a child process on the demo's graph."""

    def __init__(self, bag: Path, env: dict, log: Path) -> None:
        self.bag, self.log = bag, log
        self.proc = spawn("record", [sys.executable, "-m", "phaser_ros.cli", "record", str(bag),
                                     "--topics", *RECORD_TOPICS], env, log)

    def wait_subscribed(self, topics, timeout_s: float, spin) -> None:
        """Wait until the recorder logs a subscription to each of ``topics``."""
        deadline = time.monotonic() + timeout_s
        while True:
            text = self.log.read_text(errors="replace")
            missing = [t for t in topics if f"subscribed to {t} " not in text]
            if not missing:
                return
            if not self.proc.alive():
                raise RuntimeError(f"recorder exited with {self.proc.proc.returncode}:\n"
                                   f"{text[-2000:]}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"recorder not subscribed to {missing} after {timeout_s:g} s "
                                   f"(log {self.log})")
            spin(0.1)

    def counts(self, timeout_s: float, spin) -> dict[str, int] | None:
        """The recorder's messages per topic so far (SIGUSR1, then its ``counts`` log line);
        None if it did not answer within ``timeout_s``."""
        import signal

        before = self.log.read_text(errors="replace").count("] counts ")
        os.kill(self.proc.pid, signal.SIGUSR1)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.proc.alive():
            lines = [ln for ln in self.log.read_text(errors="replace").splitlines()
                     if "] counts " in ln]
            if len(lines) > before:
                return json.loads(lines[-1].split("] counts ", 1)[1])
            spin(0.05)
        return None

    def catch_up(self, expected: dict[str, int], timeout_s: float, spin) -> str:
        """Wait until the recorder has received ``expected`` messages per topic (it lags on a
        loaded machine: stopped at once, it would lose what it has not taken yet). Returns
        '' when it has, else a note saying what it lacks."""
        deadline = time.monotonic() + timeout_s
        got: dict[str, int] | None = None
        while time.monotonic() < deadline:
            got = self.counts(max(0.1, deadline - time.monotonic()), spin)
            if got is None:
                break
            if all(got.get(t, 0) >= n for t, n in expected.items()):
                return ""
            spin(0.2)
        have = "no answer" if got is None else ", ".join(
            f"{t} {got.get(t, 0)} of {n}" for t, n in expected.items())
        return f"note: the recorder did not catch up within {timeout_s:g} s ({have})"

    def stop(self, timeout_s: float = 60.0) -> int:
        """SIGINT, then SIGKILL after ``timeout_s``: closing a large bag on a loaded machine
        takes a while, and a killed recorder leaves no bag metadata."""
        return self.proc.stop(timeout_s)



def _log_tail(path: Path, lines: int = 15) -> list[str]:
    """The last ``lines`` lines of a child's log (why it exited abnormally)."""
    try:
        return path.read_text(errors="replace").splitlines()[-lines:]
    except FileNotFoundError:
        return []


def _params_model_file(params_file: str | None) -> str:
    """The controller's ``model_file`` in a parameter file ('' if none or unreadable)."""
    if not params_file:
        return ""
    import yaml

    try:
        doc = yaml.safe_load(Path(params_file).read_text(encoding="utf-8")) or {}
        return str(doc.get("controller", {}).get("ros__parameters", {}).get("model_file") or "")
    except (OSError, yaml.YAMLError, AttributeError):
        return ""


def _plateau_amplitudes(params: dict) -> tuple:
    if params["kind"] == "fig18":
        return tuple(float(a) for a in params["amplitudes"])
    return (float(params["amplitude"]),)


def _signal_duration(name: str, params: dict, fs_hz: float) -> float:
    from phaser_ros.core.signals import SetpointGenerator

    if params["kind"] == "sine":
        return (SINE_LOOPS + 0.75) / params["frequency_hz"]
    p = dict(params)
    kind = p.pop("kind")
    return float(SetpointGenerator(kind, fs_hz=fs_hz, **p).duration_s)


def _plot(runs: list[Run], rows: list[dict], out_dir: Path, repeats: int) -> list[Path]:
    """One figure per signal: the open loop's error loop apart, a panel per closed-loop mode
    (first repeat's trace, M and spread of the table), and for Fig. 18 the error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np

    from phaser_ros.plots import Trace, error_figure, save

    paths = []
    for sig in dict.fromkeys(r.signal for r in runs):
        table = {row["mode"]: row for row in rows if row["signal"] == sig}
        traces = {}
        for run in (r for r in runs if r.signal == sig and r.repeat == 0):
            row = table[run.mode]
            c = np.asarray(run.cycles, dtype=float)
            t = (c - c[0]) / 1000.0 if c.size else None
            traces[run.mode] = Trace(run.mode, np.asarray(run.r), np.asarray(run.y), row["M"],
                                     row["M_spread"], t,
                                     smooth_hz=0.0 if run.mode == OPEN_LOOP else PLOT_LOWPASS_HZ)
        closed = [tr for m, tr in traces.items() if m != OPEN_LOOP]
        what = ("Fig. 18 signal (stepped plateaus: amplitude 4.2 to 0.6, 0.5 to 2 Hz)"
                if sig == "fig18" else "sine, amplitude 3, 1 Hz")
        fig = error_figure(
            f"demo over ROS 2, piezo: tracking error y - r, {what}", closed,
            traces.get(OPEN_LOOP), over_time=sig == "fig18",
            note=("M: the monitor's average measure, "
                  + ("eq. 22 over the 5 plateaus' loops" if sig == "fig18"
                     else f"mean over {SINE_LOOPS} loops")
                  + f", mean of {repeats} run(s) ± spread; traces: the first run, with gaps "
                    "where the demo missed controller_state samples"))
        paths.append(Path(save(fig, out_dir / f"demo_loops_{sig}.png")))
    return paths


class _Listener:
    """The demo's subscriptions: the monitor's loops into the current run, and the
    controller's state (reference, feedback, cycle) by stamp."""

    def __init__(self, node) -> None:
        from msg_defs.msg import ControllerState, HysteresisMetrics
        from phaser_ros.ros.qos import METRICS_QOS, STATE_READER_QOS

        self.current: Run | None = None
        self.cycles: list[tuple[int, float]] = []  # (cycle, stamp s) first and last
        self.states: list[tuple[int, float, float, int]] = []  # (ns, reference, feedback, cycle)
        self.running_mode = ""  # the mode of the controller in force (controller_state.mode)
        node.create_subscription(HysteresisMetrics, "hysteresis_metrics", self._on_metrics,
                                 METRICS_QOS)
        node.create_subscription(ControllerState, "controller_state", self._on_state,
                                 STATE_READER_QOS)

    def _on_metrics(self, m) -> None:
        if self.current is not None:
            self.current.metrics.append(m)

    def _on_state(self, s) -> None:
        self.running_mode = s.mode
        ns = stamp_to_ns(s.header.stamp)
        if not self.cycles:
            self.cycles[:] = [(s.cycle, ns * 1e-9), (s.cycle, ns * 1e-9)]
        else:
            self.cycles[1] = (s.cycle, ns * 1e-9)
        self.states.append((ns, s.reference, s.feedback, s.cycle))

    def take_states(self, run: Run, t0_ns: int, t1_ns: int) -> None:
        """The run's samples by controller stamp (immune to delivery lag)."""
        keep = [st for st in self.states if t0_ns <= st[0] <= t1_ns]
        run.r = [st[1] for st in keep]
        run.y = [st[2] for st in keep]
        run.cycles = [st[3] for st in keep]
        self.states.clear()

    def rate_hz(self) -> float:
        """The controller rate from the first and last controller_state seen (Hz)."""
        c = self.cycles
        if len(c) == 2 and c[1][1] > c[0][1]:
            return (c[1][0] - c[0][0]) / (c[1][1] - c[0][1])
        return math.nan


def _check_args(args) -> str | None:
    """What is wrong with the arguments (None: nothing)."""
    from phaser_ros.core.parameters import CONFIG_MODES

    if args.params_file and not Path(args.params_file).is_file():
        return f"--params-file {args.params_file}: no such file"
    bad = [m for m in args.modes if m not in CONFIG_MODES]
    if bad:
        return f"unknown mode(s) {bad}; choose from {', '.join(CONFIG_MODES)}"
    if args.repeats < 1:
        return f"--repeats must be >= 1, got {args.repeats}"
    return None


def _wait_for_graph(gc, graph: _Graph, listener: _Listener, timeout_s: float) -> None:
    """Until every node service the demo calls is up and the controller publishes."""
    from std_srvs.srv import Trigger

    for srv in ("/actuator/reset", "/controller/reset", "/monitor/reset", "/setpoint/start",
                "/setpoint/stop"):
        deadline = time.monotonic() + timeout_s
        while True:
            graph.check_alive()
            try:
                gc.wait_for_service(Trigger, srv, timeout_s=1.0)
                break
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"node service {srv} did not appear in "
                                       f"{timeout_s:g} s") from None
    gc.wait_for(lambda: len(listener.cycles) > 0, 20.0, "controller_state")


def _switch(gc, graph: _Graph, listener: _Listener, mode: str, k0: float) -> None:
    """Put the controller in ``mode`` (the open loop: gain_only at loop gain 0) and wait until
    the new controller, designed in the node's worker process, is in force."""
    swaps = len(graph.log_lines("controller", _SWAP_LINE))
    gc.require(gc.set_parameters_atomically("/controller", (
        {"mode": "gain_only", "loop_gain": 0.0} if mode == OPEN_LOOP
        else {"mode": mode, "loop_gain": k0}), timeout_s=SERVICE_TIMEOUT_S))
    want = "gain_only" if mode == OPEN_LOOP else mode
    gc.wait_for(lambda: listener.running_mode == want and len(
        graph.log_lines("controller", _SWAP_LINE)) > swaps, 60.0,
        f"controller in {mode!r} mode")


def _run_signal(gc, listener: _Listener, sig: str, params: dict, mode: str, rep: int,
                new_signal: bool = True) -> Run:
    """One run: reset the loop at the signal's start value, play the signal, collect the
    monitor's loops and the controller's samples (``new_signal``: set the setpoint node's
    signal parameters first)."""
    t_out = SERVICE_TIMEOUT_S
    if new_signal:
        gc.require(gc.set_parameters_atomically("/setpoint", params, timeout_s=t_out))
    duration = _signal_duration(sig, params, 1000.0)
    gc.trigger("/setpoint/stop", timeout_s=t_out)
    gc.trigger("/actuator/reset", timeout_s=t_out)
    gc.trigger("/controller/reset", timeout_s=t_out)
    gc.spin_for(0.6)  # the loop settles at the signal's t=0 value
    gc.trigger("/monitor/reset", timeout_s=t_out)
    run = Run(sig, mode, repeat=rep, plateaus=_plateau_amplitudes(params), duration_s=duration)
    listener.current = run
    t0_ns = time.time_ns()
    gc.trigger("/setpoint/start", timeout_s=t_out)
    t0 = time.monotonic()
    if params["kind"] == "sine":
        gc.wait_for(lambda: len(run.metrics) >= SINE_LOOPS, duration + 10.0,
                    f"{SINE_LOOPS} loops from the monitor")
        listener.current = None  # stopping (a step to the start value) is no loop
        del run.metrics[SINE_LOOPS:]
    else:
        # the last plateau loop closes when ~/stop steps the reference
        # down to the signal's start value: keep listening until then
        gc.wait_for(lambda: time.monotonic() - t0 >= duration + 0.3,
                    duration + 10.0, "the end of the signal")
    t1_ns = time.time_ns()  # the plots end here, before the step of ~/stop
    gc.trigger("/setpoint/stop", timeout_s=t_out)
    if params["kind"] == "fig18":
        want = len(params["amplitudes"]) * params["periods_per_plateau"]
        try:
            gc.wait_for(lambda: sum(run.plateau_of(m) is not None
                                    for m in run.metrics) >= want, 3.0,
                        f"{want} plateau loops")
        except TimeoutError:
            pass  # reported as fewer loops in the table
    gc.spin_for(0.1)  # late deliveries of the controller_state samples
    listener.current = None
    listener.take_states(run, t0_ns, t1_ns)
    return run


def _plan(modes: tuple, repeats: int, first: str | None = None
          ) -> list[tuple[str, dict, int, str]]:
    """``(signal, params, repeat, mode)`` in run order: repeat by repeat, mode by mode, both
    signals after one switch (the module docstring); ``first`` (the mode the controller
    starts in), if among ``modes``, first in each repeat."""
    order = ([first] if first in modes else []) + [m for m in modes if m != first]
    return [(sig, params, rep, mode) for rep in range(repeats) for mode in order
            for sig, params in SIGNALS.items()]


def _print_table(rows: list[dict], repeats: int, missed: int) -> None:
    print()
    print(f"{'signal':8s} {'mode':26s} {'loops':>5s} {'L':>10s} {'M':>10s} {'spread':>9s} "
          f"{'M/pp':>9s} {'lag (deg)':>10s} {'|e|<50Hz':>9s} {'|e|>100Hz':>10s}  M per run")
    for row in rows:
        print(f"{row['signal']:8s} {row['mode']:26s} {row['loops']:5d} {row['L']:10.4f} "
              f"{row['M']:10.5f} {row['M_spread']:9.5f} {row['M_normalized']:9.5f} "
              f"{row['lag_deg']:10.3f} {row['error_peak_below_50hz']:9.4f} "
              f"{row['error_peak_above_100hz']:10.4f}  "
              + " ".join(f"{v:.5f}" for v in row["M_runs"]))
    spread = ("the per-loop standard deviation of M within a plateau (one run: --repeats 2 or "
              "--full add the run-to-run spread)" if repeats == 1 else
              "the larger of the per-loop standard deviation of M within a plateau and the "
              "standard deviation between the runs")
    print(f"(M: mean over {repeats} interleaved run(s); spread: {spread}; |e|<50Hz, |e|>100Hz: "
          "peak tracking error r - y below 50 Hz and above 100 Hz, zero-phase Butterworth "
          "per stretch of consecutive controller cycles (controller_state samples the demo "
          f"missed: {missed}); the timing error budget asks >100 Hz <= <50 Hz)")


def _write_json(path: str, rows: list[dict], **doc) -> None:
    keys = ("signal", "mode", "repeats", "loops", "L", "M", "M_spread", "M_runs",
            "M_spread_loops", "M_spread_runs", "M_normalized", "lag_deg", "plateaus",
            "error_peak_below_50hz", "error_peak_above_100hz", "transition_loops", "per_loop")
    doc = dict(runs=[{k: row[k] for k in keys} for row in rows], **doc)
    Path(path).write_text(json.dumps(jsonable(doc), indent=2) + "\n")
    print(f"json: {path}")


def _run_demo(args, env: dict, out_dir: Path) -> int:
    """Start the graph, run the plan, stop every child; then report (see the module docstring)."""
    t_begin = time.monotonic()
    problem = _check_args(args)
    if problem:
        print(f"phaser-ros demo: {problem}", file=sys.stderr)
        return 2
    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    graph = _Graph(env, log_dir)
    # the design's recommended mode and its model (the JSON beside the parameter file)
    side = model_side_file(args.params_file)
    designed = recommended_from(side)
    ctl_args: tuple = ()
    if side is not None and not _params_model_file(args.params_file):
        ctl_args = ("-p", f"model_file:={side.resolve()}")
    graph.start(args.rt_priority, args.params_file, ctl_args,
                stamped=args.setpoint_topic == "setpoint_stamped",
                actuator_args=tuple(a for kv in args.actuator_param for a in ("-p", kv)))

    import rclpy

    from phaser_ros.ros.client import GraphClient
    from phaser_ros.ros.runtime import make_executor

    rclpy.init(args=sys.argv[:1])  # the demo's own arguments are no ROS arguments
    node = rclpy.create_node("phaser_demo")
    executor = make_executor()
    executor.add_node(node)
    gc = GraphClient(node, executor)
    listener = _Listener(node)
    runs: list[Run] = []
    recorder: _Recorder | None = None
    record_code: int | None = None
    try:
        _wait_for_graph(gc, graph, listener, args.startup_timeout)
        if args.record:
            recorder = _Recorder(Path(args.record), env, log_dir / "record.log")
            recorder.wait_subscribed(("/controller_state", "/hysteresis_metrics"),
                                     args.startup_timeout, gc.spin_for)
            print(f"recording {' '.join(RECORD_TOPICS)} to {args.record}", flush=True)
        print(f"nodes up after {time.monotonic() - t_begin:.1f} s "
              f"(ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']})", flush=True)
        start = gc.get_parameters("/controller", ["mode", "loop_gain", "model_file"],
                                  timeout_s=SERVICE_TIMEOUT_S)
        configured, k0 = start["mode"], start["loop_gain"]
        recommended = designed or configured
        print(f"recommended mode {recommended} ("
              + (f"design's recommendation in {side}" if designed else "the configured mode")
              + (f"; model_file {start['model_file']}" if start["model_file"] else "") + ")",
              flush=True)
        chosen = tuple(dict.fromkeys(args.modes))
        modes = (OPEN_LOOP, *chosen, *((recommended,) if recommended not in chosen else ()))
        in_force = configured  # the controller starts in it: run it first, without a switch
        playing = None  # the setpoint node's signal
        for sig, params, rep, mode in _plan(modes, args.repeats, first=configured):
            graph.check_alive()
            t_run = time.monotonic()
            if mode != in_force:
                _switch(gc, graph, listener, mode, k0)
                in_force = mode
            run = _run_signal(gc, listener, sig, params, mode, rep, new_signal=sig != playing)
            playing = sig
            runs.append(run)
            row = run.row()
            print(f"  {sig:6s} {mode:17s} run {rep + 1}/{args.repeats} loops "
                  f"{row['loops']:3d} (+{row['transition_loops']} "
                  f"transition)  L {row['L']:.4f}  M {row['M']:.5f} "
                  f"(spread {row['M_spread']:.5f})  lag {row['lag_deg']:+.3f} deg  "
                  f"[{time.monotonic() - t_run:.1f} s]", flush=True)
        if recorder is not None and recorder.proc.alive():
            # every loop the demo saw, in the bag too (stopped at once, a recorder behind on a
            # loaded machine loses what it has not taken yet)
            note = recorder.catch_up({"/hysteresis_metrics": sum(len(r.metrics) for r in runs)},
                                     args.startup_timeout, gc.spin_for)
            if note:
                print(note, file=sys.stderr, flush=True)
    finally:
        listener.current = None
        if recorder is not None:
            record_code = recorder.stop()
        codes = graph.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    return _report(args, out_dir, runs, modes, graph, listener.rate_hz(), codes, recorder,
                   record_code, recommended, configured, side, env, t_begin)


def _report(args, out_dir: Path, runs: list[Run], modes: tuple, graph: _Graph, rate: float,
            codes: dict, recorder, record_code, recommended: str, configured: str,
            side: Path | None, env: dict, t_begin: float) -> int:
    """Table, verdict, controller figures, traces, plots, JSON; the exit code."""
    sigs = list(SIGNALS)
    rows = sorted(combine([r.row() for r in runs]),
                  key=lambda row: (sigs.index(row["signal"]), modes.index(row["mode"])))
    _print_table(rows, args.repeats, sum(r["states_missed"] for r in rows))
    ok, verdicts = verdict(rows, recommended)
    for line in verdicts:
        print(line)
    print(f"controller rate (measured from controller_state): {rate:.1f} Hz")
    for line in graph.log_lines("controller", "]: cycles ") + graph.log_lines(
            "controller", "]: period mean") + graph.log_lines("controller", "latency p50"):
        print(f"controller: {line}")
    import numpy as np

    np.savez_compressed(out_dir / "demo_runs.npz", **{
        f"{r.signal}_{r.mode}_run{r.repeat}_{k}": np.asarray(getattr(r, k))
        for r in runs for k in ("r", "y", "cycles")})
    paths = [] if args.no_plots else _plot(runs, rows, out_dir, args.repeats)
    for p in paths:
        print(f"plot: {p}")
    elapsed = time.monotonic() - t_begin
    print(f"demo took {elapsed:.1f} s; node exit codes {codes}")
    if args.json:
        _write_json(args.json, rows, controller_rate_hz=rate, passed=bool(ok),
                    recommended_mode=recommended, configured_mode=configured,
                    repeats=args.repeats, full=bool(args.full),
                    model_file=None if side is None else str(side), verdict=verdicts,
                    elapsed_s=elapsed, params_file=args.params_file,
                    ros_domain_id=int(env["ROS_DOMAIN_ID"]))
    if recorder is not None:
        print(f"bag: {args.record} (recorder exit code {record_code}; "
              f"'phaser-ros analyze {args.record}' reproduces the monitor's loops)")
        codes = dict(codes, recorder=record_code)
    bad_exit = {k: v for k, v in codes.items() if v != 0}
    if bad_exit:
        print(f"nodes exited abnormally: {bad_exit}", file=sys.stderr)
        logs = dict(graph.logs, **({"recorder": recorder.log} if recorder is not None else {}))
        for name in bad_exit:
            log = logs.get(name)
            tail = _log_tail(log) if log is not None else []
            if tail:
                print(f"last lines of {log}:\n  " + "\n  ".join(tail), file=sys.stderr)
        return 1
    return 0 if ok else 1


def main(argv=None) -> int:
    """Run the demo; return the exit code."""
    args = _parse(sys.argv[1:] if argv is None else argv)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = child_env()
    try:
        return _run_demo(args, env, out_dir)
    except (RuntimeError, TimeoutError) as exc:
        print(f"phaser-ros demo: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
