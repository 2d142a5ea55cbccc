"""One hold or skipped command injected into an offline identification, cell by cell.

Runs the plan of ``phaser-ros identify --preset P [--quick]`` on the simulated
transducer with the actuator's cycle sequence changed at one sample (a hold:
the previous command applied again, the excitation paused for a cycle; a
skip: one command never applied), pairs the record with
:func:`phaser_ros.core.actuator_id.pair_samples` from what a ROS run would
receive (displacement, ``command_applied`` echo, the commands sent), and
prints, for each margin segment the departure is put in, the error of that
cell and of the later cells of its run against the clean offline run: as
identify estimates them (departures fitted) and with the plain lock-in
against the excitation time, and why a cell is not used
(:func:`~phaser_ros.core.actuator_id.margin_problem`).

    .venv/bin/python tools/identify_departures.py --quick --kind skip --where window \
        --amplitude 1 --frequencies 150 200 230 260 320 396 490

(about 25 s per departure on the project's machine).  With ``--random-rate R``
departures are put at random in a fraction R of the plan's samples (a fifth of
them skips), the record is analysed and designed as identify does (cells it
would play again kept as the least disturbed) and written to ``--out PREFIX``
(``.yaml`` and ``.identification.json``) for ``phaser-ros compare --config``:

    .venv/bin/python tools/identify_departures.py --quick --random-rate 0.003 --seed 1 \
        --out /tmp/dep && phaser-ros compare --config /tmp/dep.yaml
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phaser_ros.core import actuator_id as A  # noqa: E402
from phaser_ros.core.excitation import default_plan  # noqa: E402
from phaser_ros.core.transducer import make_transducer  # noqa: E402


def simulate(plan, events: dict, plant) -> A.Record:
    """The plan with ``events`` {plan sample: 'hold' | 'skip'}, paired as a ROS run is."""
    tau = plan.samples()
    u_plan, seg = plan.commands(tau)
    applied, k, events = [], 0, dict(events)
    while k < tau.size:
        ev = events.pop(k, None)
        if ev == "hold" and applied:
            applied.append(applied[-1])
            continue
        k += ev == "skip"
        if k >= tau.size:
            break
        applied.append(k)
        k += 1
    applied = np.asarray(applied)
    u = u_plan[applied]
    plant.reset()
    y = np.asarray(plant.simulate(u), dtype=float)
    period, start = int(round(1e9 / plan.fs_hz)), 10**12
    stamps = start + np.arange(applied.size, dtype=np.int64) * period
    disp = list(zip(stamps.tolist(), (stamps + period // 10).tolist(), y.tolist()))
    echo = list(zip(stamps.tolist(), u.tolist()))
    first: dict[int, int] = {}
    for c, kk in enumerate(applied.tolist()):
        first.setdefault(kk, c)
    sent, last = [], 0
    for kk in range(tau.size):  # published before the cycle that applies it; a skipped one too
        c = first.get(kk)
        if c is None:
            pub = start + first.get(kk + 1, last) * period - period // 2
        else:
            pub, last = start + c * period - period // 4, c
        sent.append((pub, start + int(round(tau[kk] * 1e9)), float(u_plan[kk]), int(seg[kk])))
    return A.pair_samples(disp, echo, sent, start, plan.fs_hz, "ros")


def margin_cells(record: A.Record, plan) -> dict:
    ident = A.analyse(record, plan)
    return {(r.segment.amplitude, r.segment.frequency_hz): r for r in ident.results
            if r.segment.kind == "margin" and r.used}


def random_departures(plan, plant, args) -> int:
    """``--random-rate``: the design from a record with random holds and skips."""
    import json

    from phaser_ros.apps.identify import summary_dict
    from phaser_ros.core.transducer import PRESETS

    rng = np.random.default_rng(args.seed)
    ks = np.nonzero(rng.random(plan.samples().size) < args.random_rate)[0]
    events = {int(k): ("skip" if rng.random() < 0.2 else "hold") for k in ks}
    rec = simulate(plan, events, plant)
    ident = A.analyse(rec, plan)
    checks = A.check(ident, nominal_amplitude=PRESETS[args.preset].nominal_amplitude)
    print(f"{len(events)} departures: ring-downs fitted in the used margin cells "
          f"{checks['margin_departures_fitted']}, cells identify would play again "
          f"{len(checks['margin_unusable'])} of {len(plan.of_kind('margin'))}")
    if args.out:
        model = A.fit_model(ident, tuple(checks["quasistatic_hz"]))
        js = args.out + ".identification.json"
        config = A.design(ident, model=model, model_file=str(Path(js).resolve()))
        config = config.replace(notes={"identified_by": "tools/identify_departures.py",
                                       "preset": args.preset})
        Path(js).write_text(json.dumps(summary_dict(ident, checks, config, model), indent=1))
        config.write_yaml(args.out + ".yaml")
        print(f"design {config.mode}, K {config.loop_gain:.6g}; wrote {args.out}.yaml")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="piezo", choices=("piezo", "sma"))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--kind", default="skip", choices=("skip", "hold"))
    p.add_argument("--where", default="window",
                   help="'window' (37 %% into the window) or a fraction of the settling")
    p.add_argument("--amplitude", type=float, default=1.0)
    p.add_argument("--frequencies", type=float, nargs="+")
    p.add_argument("--random-rate", type=float, help="departures in this fraction of samples")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", help="with --random-rate: YAML and JSON prefix")
    args = p.parse_args(argv)
    plan = default_plan(args.preset, quick=args.quick)
    plant = make_transducer(args.preset, fs_hz=plan.fs_hz)
    if args.random_rate is not None:
        return random_departures(plan, plant, args)
    if not args.frequencies:
        p.error("--frequencies (or --random-rate) is required")
    clean = {(r.segment.amplitude, r.segment.frequency_hz): r
             for r in A.offline_identification(args.preset, plan).results
             if r.segment.kind == "margin"}

    def err(r, key):
        c = clean[key]
        return 100 * (r.gain / c.gain - 1), (r.phase_deg - c.phase_deg + 180) % 360 - 180

    for s in plan.of_kind("margin"):
        if s.amplitude != args.amplitude or min(abs(s.frequency_hz - f) for f in
                                                args.frequencies) > 0.6:
            continue
        a, b = s.window_s
        at = a + 0.37 * (b - a) if args.where == "window" else \
            s.t0_s + float(args.where) * (a - s.t0_s)
        rec = simulate(plan, {int(math.ceil(at * plan.fs_hz)): args.kind}, plant)
        new = margin_cells(rec, plan)
        rec.applied = None  # the plain lock-in against the excitation time
        old = margin_cells(rec, plan)
        key = (s.amplitude, s.frequency_hz)
        later = [k for k in clean if k[0] == s.amplitude and k[1] > s.frequency_hz]
        worst = max(later, key=lambda k: abs(err(new[k], k)[1]), default=None)
        dg, dp = err(new[key], key)
        og, op = err(old[key], key)
        why = A.margin_problem(new[key], plan.fs_hz) or "used"
        line = (f"A={s.amplitude:g} f={s.frequency_hz:8.3f} Hz: fitted {dg:+8.3f} % "
                f"{dp:+8.3f} deg ({why}); plain {og:+8.3f} % {op:+8.3f} deg")
        if worst is not None:
            wg, wp = err(new[worst], worst)
            flagged = [k[1] for k in later if A.margin_problem(new[k], plan.fs_hz)]
            line += (f"; worst later cell {worst[1]:g} Hz {wg:+.3f} % {wp:+.3f} deg, "
                     f"not used: {[round(f, 1) for f in flagged]}")
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
