#!/usr/bin/env python3
"""Per tick whose command was missing: how far the applied command (the actuator's estimate,
or the held one) was from the command the controller computed for that tick.

Usage: tools/kick_estimate_check.py TRACE_DIR (see tools/kick_attribution.py). For each
actuator tick whose newest command was an older period's, and whose own command the
controller did compute (its cycle of the grid slot before the tick ran): |ideal - held| and
|ideal - applied| (applied = held when the actuator holds), summed and the largest.
"""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import kick_attribution as ka  # noqa: E402


def main(argv=None) -> int:
    d = ka.Path((argv or sys.argv[1:])[0])
    act, ctl = ka._load(d, "actuator"), ka._load(d, "controller")
    kc, kA = ka.grid(ctl["deadline_ns"]), ka.grid(act["deadline_ns"])
    by_cmd = {int(ns): i for i, ns in enumerate(ctl["cmd_ns"])}
    by_k = {}
    for i, k in enumerate(kc):
        by_k.setdefault(int(k), i)
    hold, appl, n, est = [], [], 0, 0
    for i, k in enumerate(kA):
        j = by_cmd.get(int(act["cmd_stamp_ns"][i]))
        if j is None or act["timed_out"][i] or int(kc[j]) >= int(k) - 1:
            continue
        n += 1
        w = by_k.get(int(k) - 1)
        if w is None:
            continue
        ideal, held, applied = ctl["u"][w], ctl["u"][j], act["u"][i]
        est += applied != held
        hold.append(abs(ideal - held))
        appl.append(abs(ideal - applied))
    hold, appl = np.array(hold), np.array(appl)
    print(f"ticks without their command {n}; with the ideal known {hold.size}; applied an "
          f"estimate {est}")
    if hold.size:
        print(f"|ideal - held|    sum {hold.sum():.4f} max {hold.max():.4f} mean {hold.mean():.5f}")
        print(f"|ideal - applied| sum {appl.sum():.4f} max {appl.max():.4f} mean {appl.mean():.5f}"
              f"; worse than holding at {int(np.sum(appl > hold + 1e-12))} ticks "
              f"(by at most {np.max(appl - hold):.4f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
