#!/usr/bin/env python3
"""Where a loop thread was when it was off the CPU too long: a scheduler trace, read.

Usage::

    perf record -a -k CLOCK_MONOTONIC -e sched:sched_switch -e sched:sched_waking -o F ...
    perf script -i F -F tid,cpu,time,event,trace > F.txt
    tools/sched_offcpu.py F.txt --tid NAME=TID [--tid ...] [--threshold-ms 5] [--json OUT]

For each named thread (a loop thread: found by its 100 us EEVDF slice in
``/proc/<pid>/task/<tid>/sched``), every stretch from a switch-out to the
next switch-in longer than the threshold, split into

* ``slept``: switched out asleep until its ``sched_waking`` (a timer, a
  futex -- the GIL, a mutex -- or a socket);
* ``waited``: woken (or preempted, ``prev_state=R``) and runnable, but not
  running: the CPU went to someone else;

with, per CPU, what ran meanwhile (ms per thread, the top ones) and the
longest span with no scheduler event at all on that CPU (a vCPU the host did
not run shows as a CPU with nothing switching although threads were waiting).
Times are CLOCK_MONOTONIC seconds, the clock the loops tick on.
"""

from __future__ import annotations

import argparse
import bisect
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

_LINE = re.compile(r"^\s*(\d+)\s+\[(\d+)\]\s+([\d.]+):\s+sched:(sched_switch|sched_waking):\s+(.*)$")
_FIELD = re.compile(r"(\w+)=(\S+)")


def parse(lines):
    """Events ``(t_s, cpu, kind, fields)`` of ``perf script -F tid,cpu,time,event,trace``."""
    for line in lines:
        m = _LINE.match(line)
        if not m:
            continue
        _tid, cpu, t, kind, rest = m.groups()
        if kind == "sched_switch":
            prev, _, nxt = rest.partition("==>")
            f = {"prev_" + k if not k.startswith("prev_") else k: v
                 for k, v in _FIELD.findall(prev)}
            f.update({k: v for k, v in _FIELD.findall(nxt)})
        else:
            f = dict(_FIELD.findall(rest))
        yield float(t), int(cpu), kind, f


def find_stretches(events, tids: dict[str, int], threshold_s: float) -> list[dict]:
    """Stretches of the named threads off the CPU for longer than ``threshold_s``.

    ``events``: :func:`parse`'s events in time order, read once (a trace of
    minutes is millions of lines: nothing but the named threads' state is kept).
    """
    want = {tid: name for name, tid in tids.items()}
    out_at: dict[int, tuple[float, str]] = {}  # tid -> (switch-out time, prev_state)
    woken_at: dict[int, float] = {}
    found = []
    for t, cpu, kind, f in events:
        if kind == "sched_waking":
            pid = int(f.get("pid", -1))
            if pid in out_at and pid not in woken_at:
                woken_at[pid] = t
            continue
        prev, nxt = int(f["prev_pid"]), int(f["next_pid"])
        if prev in want:
            out_at[prev] = (t, f.get("prev_state", "?"))
            woken_at.pop(prev, None)
        if nxt in out_at:
            t_out, state = out_at.pop(nxt)
            t_wake = woken_at.pop(nxt, None)
            if t - t_out > threshold_s:
                preempted = state.startswith("R")
                slept = 0.0 if preempted else ((t_wake if t_wake is not None else t) - t_out)
                found.append({"thread": want[nxt], "tid": nxt, "t_out": t_out, "t_in": t,
                              "off_ms": (t - t_out) * 1e3, "slept_ms": slept * 1e3,
                              "waited_ms": (t - t_out - slept) * 1e3, "out_state": state,
                              "cpu_in": cpu})
    return found


def describe(events, stretches: list[dict], top: int = 4) -> list[dict]:
    """Add to each stretch what ran on each CPU meanwhile (``cpus``); ``events`` read once."""
    if not stretches:
        return stretches
    order = sorted(range(len(stretches)), key=lambda i: stretches[i]["t_out"])
    starts = [stretches[i]["t_out"] for i in order]
    longest = max(s["t_in"] - s["t_out"] for s in stretches)
    use = [defaultdict(lambda: defaultdict(float)) for _ in stretches]  # [i][cpu][thread]
    last = [dict() for _ in stretches]  # [i][cpu] -> last event time in the window
    quiet = [defaultdict(float) for _ in stretches]
    cpus: set[int] = set()

    def overlapping(a: float, b: float):
        """Stretches with t_out <= b and t_in >= a."""
        for k in range(bisect.bisect_left(starts, a - longest), bisect.bisect_right(starts, b)):
            i = order[k]
            if stretches[i]["t_in"] >= a:
                yield i

    running: dict[int, tuple[int, str, float]] = {}
    for t, cpu, kind, f in events:
        cpus.add(cpu)
        for i in overlapping(t, t):
            prev_t = last[i].get(cpu, stretches[i]["t_out"])
            quiet[i][cpu] = max(quiet[i][cpu], t - prev_t)
            last[i][cpu] = t
        if kind != "sched_switch":
            continue
        if cpu in running:
            pid, comm, a = running[cpu]
            if pid != 0:
                for i in overlapping(a, t):
                    s = stretches[i]
                    span = min(t, s["t_in"]) - max(a, s["t_out"])
                    if span > 0.0:
                        use[i][cpu][f"{comm}/{pid}"] += span
        running[cpu] = (int(f["next_pid"]), f.get("next_comm", "?"), t)
    for i, s in enumerate(stretches):
        per_cpu = {}
        for cpu in sorted(cpus):
            gap = max(quiet[i][cpu], s["t_in"] - last[i].get(cpu, s["t_out"]))
            u = use[i][cpu]
            per_cpu[str(cpu)] = {
                "top_ms": sorted(((k, round(v * 1e3, 3)) for k, v in u.items()),
                                 key=lambda kv: -kv[1])[:top],
                "busy_ms": round(sum(u.values()) * 1e3, 3),
                "longest_no_event_ms": round(gap * 1e3, 3)}
        s["cpus"] = per_cpu
    return stretches


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("script", type=Path, help="perf script -F tid,cpu,time,event,trace output")
    ap.add_argument("--tid", action="append", default=[], metavar="NAME=TID",
                    help="a thread to follow (repeatable)")
    ap.add_argument("--threshold-ms", type=float, default=5.0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    tids = {}
    for item in args.tid:
        name, _, tid = item.partition("=")
        if not name or not tid.isdigit():
            ap.error(f"--tid wants NAME=TID, got {item!r}")
        tids[name] = int(tid)
    if not tids:
        ap.error("give at least one --tid NAME=TID")
    with args.script.open() as fh:
        found = find_stretches(parse(fh), tids, args.threshold_ms * 1e-3)
    with args.script.open() as fh:
        describe(parse(fh), found)
    for ev in found:
        print(f"{ev['thread']:>10} t={ev['t_out']:.6f} off {ev['off_ms']:.2f} ms "
              f"(slept {ev['slept_ms']:.2f}, waited {ev['waited_ms']:.2f}; out {ev['out_state']})")
        for cpu, c in ev["cpus"].items():
            print(f"{'':>12}cpu {cpu}: busy {c['busy_ms']:.2f} ms, no event for "
                  f"{c['longest_no_event_ms']:.2f} ms; " +
                  ", ".join(f"{k} {v:.2f}" for k, v in c["top_ms"]))
    print(f"{len(found)} stretches over {args.threshold_ms:g} ms")
    if args.json:
        args.json.write_text(json.dumps(found, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
