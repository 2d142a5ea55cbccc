"""Late commands injected into an offline identification: each margin cell against the clean run.

Runs the plan of ``phaser-ros identify --preset P [--quick]`` on the simulated
transducer with the actuator's behaviour at a late command, as the ROS run
has it: at a tick whose command has not arrived, the actuator applies its
missing-command estimate (``MissingCommandEstimator``, the node's default
``trend``; ``--hold`` for ``missing_command_action: hold``) and the late
command is superseded by the next one (never applied).  The record is paired
with :func:`phaser_ros.core.actuator_id.pair_samples` from what a ROS run
receives (displacement, ``command_applied`` echo, the commands sent) and
analysed as identify does.  Prints each margin cell's gain and phase error
against the clean offline run, the cells identify would play again, and with
``--out PREFIX`` writes the design (``.yaml``, ``.identification.json``) for
``phaser-ros compare --config``:

    .venv/bin/python tools/identify_departures.py --quick --late-rate 0.003 --seed 1 \
        --out /tmp/dep && .venv/bin/phaser-ros compare --config /tmp/dep.yaml
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phaser_ros.core import actuator_id as A  # noqa: E402
from phaser_ros.core.excitation import default_plan  # noqa: E402
from phaser_ros.core.departures import simulate_late_commands  # noqa: E402
from phaser_ros.core.transducer import PRESETS, make_transducer  # noqa: E402


def margin_cells(ident: A.Identification) -> dict:
    return {A._margin_key(r.segment): r for r in ident.results
            if r.segment.kind == "margin" and r.used}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="piezo", choices=("piezo", "sma"))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--rate-hz", type=float, default=None)
    p.add_argument("--late-rate", type=float, default=0.003,
                   help="fraction of the ticks whose command is late")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--protocol", default="reply", choices=("reply", "trend", "ahead"),
                   help="reply: identify's default (a late tick holds, the excitation pauses); "
                   "trend: commands on their own clock, a late one estimated by the actuator; "
                   "ahead: identify --lead-ms (as trend, each command sent --lead ticks ahead)")
    p.add_argument("--lead", type=int, default=20, help="with --protocol ahead: ticks ahead")
    p.add_argument("--out", default=None, help="write PREFIX.yaml and PREFIX.identification.json")
    args = p.parse_args(argv)
    kw = {"fs_hz": args.rate_hz} if args.rate_hz else {}
    plan = default_plan(args.preset, quick=args.quick, **kw)
    fs = plan.fs_hz
    n = plan.samples().size
    rng = np.random.default_rng(args.seed)
    late = set(np.nonzero(rng.random(int(n * 1.1)) < args.late_rate)[0].tolist())
    clean = A.analyse(A.simulate_plan(make_transducer(args.preset, fs_hz=fs), plan), plan)
    rec = simulate_late_commands(plan, late, make_transducer(args.preset, fs_hz=fs),
                                 protocol=args.protocol, lead=args.lead)
    ident = A.analyse(rec, plan)
    ref, got = margin_cells(clean), margin_cells(ident)
    print(f"{len(late)} late commands, {rec.stats['departures']} departures, "
          f"{rec.stats['not_sent']} estimated")
    print(" A      f Hz   disturbed  gain err %  phase err deg")
    worst = worst_ph = 0.0
    for key in sorted(ref):
        r0, r = ref[key], got[key]
        ge = 100 * (r.gain / r0.gain - 1)
        pe = (r.phase_deg - r0.phase_deg + 180) % 360 - 180
        if not r.disturbed:  # the cells identify uses (the others are played again)
            worst = max(worst, abs(ge))
            worst_ph = max(worst_ph, abs(pe))
        if r.disturbed or abs(ge) > 0.5 or abs(pe) > 0.5:
            print(f"{key[0]:4g} {key[1]:8.1f} {r.disturbed:6d} {ge:10.3f} {pe:10.3f}")
    checks = A.check(ident, nominal_amplitude=PRESETS[args.preset].nominal_amplitude)
    again = A.margin_runs_to_remeasure(rec, plan)
    print(f"cells used: worst gain error {worst:.3f} %, phase {worst_ph:.3f} deg; "
          f"segments to play again {len(again)}; "
          f"checks ok {checks['ok']}")
    for prob in checks["problems"]:
        print("  problem:", prob[:300])
    if args.out:
        from phaser_ros.core.actuator_id import summary_dict

        model = A.fit_model(ident, tuple(checks["quasistatic_hz"]))
        js = args.out + ".identification.json"
        config = A.design(ident, model=model, model_file=str(Path(js).resolve()))
        config = config.replace(notes={"identified_by": "tools/identify_departures.py",
                                       "preset": args.preset})
        Path(js).write_text(json.dumps(summary_dict(ident, checks, config, model), indent=1))
        config.write_yaml(args.out + ".yaml")
        print(f"design {config.mode}, K {config.loop_gain:.6g}; wrote {args.out}.yaml")
    return 0


if __name__ == "__main__":
    sys.exit(main())
