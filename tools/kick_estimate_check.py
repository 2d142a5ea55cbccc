#!/usr/bin/env python3
"""Per actuator tick that did not run on its own command, during the demo's runs: how far the
applied command (the actuator's estimate, or the held one) was from the command the controller
computed for that tick.

Usage: tools/kick_estimate_check.py TRACE_DIR (see tools/kick_attribution.py). A tick's own
command is the one of the controller cycle of the grid slot before it; the ticks counted are
those whose command came from another cycle (an older one: missing; a later one: a late tick
that took a later tick's command) while the reference moved (the runs). Printed: |ideal -
held| (held: the command the tick was based on, as it is) and |ideal - applied|, summed and
the largest, and at how many ticks the applied one was further off than holding.
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import kick_attribution as ka  # noqa: E402


def main(argv=None) -> int:
    d = ka.Path((sys.argv[1:] if argv is None else argv)[0])
    act, ctl = ka._load(d, "actuator"), ka._load(d, "controller")
    kc, ka_ = ka.grid(ctl["deadline_ns"]), ka.grid(act["deadline_ns"])
    by_cmd = {int(ns): i for i, ns in enumerate(ctl["cmd_ns"])}
    by_k = {}
    for i, k in enumerate(kc):
        by_k.setdefault(int(k), i)
    k00 = int(kc[0])
    inrun = np.zeros(int(kc[-1]) - k00 + 10, bool)
    for i0, i1 in ka.segments(ctl):
        inrun[int(kc[i0]) - k00:int(kc[i1 - 1]) - k00] = True
    held, applied, n = [], [], 0
    for i, k in enumerate(ka_):
        j = by_cmd.get(int(act["cmd_stamp_ns"][i]))
        if j is None or act["timed_out"][i] or int(kc[j]) == int(k) - 1:
            continue
        kk = int(k) - k00
        if not (0 <= kk < inrun.size and inrun[kk]):
            continue
        n += 1
        w = by_k.get(int(k) - 1)
        if w is None:
            continue
        held.append(abs(ctl["u"][w] - ctl["u"][j]))
        applied.append(abs(ctl["u"][w] - act["u"][i]))
    h, a = np.array(held), np.array(applied)
    print(f"ticks not on their own command during the runs {n}, with their own command known "
          f"{h.size}")
    if h.size:
        print(f"|ideal - held| sum {h.sum():.4f} max {h.max():.4f}; |ideal - applied| sum "
              f"{a.sum():.4f} max {a.max():.4f}; applied further off than holding at "
              f"{int(np.sum(a > h + 1e-12))} ticks (by at most {max(np.max(a - h), 0.0):.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
