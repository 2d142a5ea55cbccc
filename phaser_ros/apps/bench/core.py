"""Micro-benchmarks of the numerical core, each beside a baseline measured in the same run.

Run ``phaser-ros bench core [--json FILE] [--quick]`` (or the repository's
``python bench/core.py ...``, a thin wrapper).  Machines are shared and
noisy: compare the ratios printed on one line, not absolute times across
runs.  Every figure is the best of a few repetitions.

1. Preisach operator: steps/s of the turning-point stack
   (:class:`PreisachOperator`) against a 100 x 100 :class:`RelayGridPreisach`.
   "Equal accuracy": the stack runs on the grid's own relays
   (``grid.tabulated_everett()``), so both compute the same model (their
   outputs are compared); the closed-form Gaussian Everett stack is shown
   too, with its distance to the grid (the grid's discretisation error).
2. Phasers: cost per sample of ``step()`` (plain floats, the 1 kHz hot path)
   and of the vectorised ``filter()`` for each kind, against a null step
   (one Python method call doing one multiply) and the 1000 us budget of a
   1 kHz loop.
3. Loop measures L/M on 10^6 samples with ~1000 loops: batch
   ``loop_measures`` (target <= 0.2 s) against the streaming
   ``LoopMeasureAccumulator`` fed sample by sample (same results checked).
4. Controller step per mode: the shipped design (:mod:`phaser_ros.ros.defaults`)
   in every mode the node runs, the ``inverse_preisach*`` ones with a 24 x 24
   Preisach model (the size ``identify`` fits), against the null step and the
   1000 us budget of a 1 kHz loop.
5. Middleware per 1 kHz message (rclpy on Fast DDS with the nodes' transport
   profile, one matched reader in this process): the nodes' publishes of CDR
   bytes written by :mod:`phaser_ros.ros.wire` against the typed publish of
   the same message (fields set as a node sets them), and the loop thread's
   decoded take (:class:`phaser_ros.ros.direct.DirectSubscription`) against
   the typed take.

The modules are imported lazily: a missing one is reported, not fatal.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["main", "bench_preisach", "bench_phasers", "bench_measures", "bench_controllers",
           "bench_middleware", "best_of"]


def best_of(fn, repeat=3):
    """Best wall time (s) of ``repeat`` calls of ``fn()``, and its last result."""
    best = float("inf")
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def preisach_input(n):
    """Decaying alternating input with minor loops, in (-1.8, 1.8)."""
    k = np.arange(n)
    env = 1.6 * np.exp(-k / n * 1.5) + 0.2
    return env * np.sin(2 * np.pi * k / 400.0) + 0.15 * np.sin(2 * np.pi * k / 37.0)


def bench_preisach(quick):
    try:
        from phaser_ros.core.preisach import GaussianEverett, PreisachOperator, RelayGridPreisach
    except ImportError as exc:  # pragma: no cover - other helper's module
        return {"error": f"phaser_ros.core.preisach unavailable: {exc}"}
    ev = GaussianEverett(weight=1.0, spread=0.5, coercivity=0.1, coercivity_scale=0.2,
                         u_min=-2.0, u_max=2.0)
    grid = RelayGridPreisach(ev, n=100)
    stack_tab = PreisachOperator(grid.tabulated_everett())
    stack_gauss = PreisachOperator(ev)
    n_stack = 5000 if quick else 20000
    n_grid = 500 if quick else 2000
    u = preisach_input(n_stack).tolist()

    def run(op, samples):
        op.reset()
        step = op.step
        return [step(v) for v in samples]

    t_tab, y_tab = best_of(lambda: run(stack_tab, u))
    t_gauss, y_gauss = best_of(lambda: run(stack_gauss, u))
    t_grid, y_grid = best_of(lambda: run(grid, u[:n_grid]))
    y_grid = np.asarray(y_grid)
    out = {
        "relays": int(grid.weight.size),
        "grid_steps_per_s": n_grid / t_grid,
        "stack_tabulated_steps_per_s": n_stack / t_tab,
        "stack_gaussian_steps_per_s": n_stack / t_gauss,
        "speedup_tabulated_vs_grid": (n_stack / t_tab) / (n_grid / t_grid),
        "max_abs_diff_tabulated_vs_grid": float(np.max(np.abs(np.asarray(y_tab[:n_grid]) - y_grid))),
        "max_abs_diff_gaussian_vs_grid": float(np.max(np.abs(np.asarray(y_gauss[:n_grid]) - y_grid))),
        "output_range": float(np.ptp(y_grid)),
    }
    # vectorised simulate() as well, where offered
    ua = np.asarray(u)
    t_sim, _ = best_of(lambda: (stack_gauss.reset(), stack_gauss.simulate(ua)))
    out["stack_gaussian_simulate_steps_per_s"] = n_stack / t_sim
    return out


class _Null:
    """Baseline: the cheapest possible step (one method call, one multiply)."""

    def __init__(self):
        self.g = 0.5

    def step(self, x):
        return self.g * x


def bench_phasers(quick):
    fs = 1000.0
    n = 5000 if quick else 20000
    x = np.sin(2 * np.pi * 2.0 * np.arange(n) / fs) + 0.3 * np.sin(2 * np.pi * 0.3 * np.arange(n) / fs)
    xl = x.tolist()
    rows = {}

    def per_sample_step(obj, two_args=False):
        if two_args:
            step = obj.step
            m = np.abs(x).tolist()
            t, _ = best_of(lambda: [step(a, b) for a, b in zip(xl, m)])
        else:
            step = obj.step
            t, _ = best_of(lambda: [step(a) for a in xl])
        return t / n * 1e6

    rows["null step (baseline)"] = {"step_us": per_sample_step(_Null())}
    try:
        from phaser_ros.core import phasers as ph
    except ImportError as exc:  # pragma: no cover
        return {"error": f"phaser_ros.core.phasers unavailable: {exc}", "rows": rows}
    makers = [
        ("IdealPhaser(30) [FFT, non-causal]", lambda: ph.IdealPhaser(30.0, fs)),
        ("HilbertPhaser(30, 31 taps)", lambda: ph.HilbertPhaser(30.0, fs, numtaps=31)),
        ("HilbertPhaser(30, 101 taps)", lambda: ph.HilbertPhaser(30.0, fs, numtaps=101)),
        ("PDPhaser(30, 2 Hz)", lambda: ph.PDPhaser(30.0, 2.0, fs)),
        ("LeadPhaser(30, order 4)", lambda: ph.LeadPhaser(30.0, (0.05, 20.0), 4, fs)),
        ("LeadPhaser(30, order 8)", lambda: ph.LeadPhaser(30.0, (0.05, 20.0), 8, fs)),
    ]
    for name, make in makers:
        try:
            p = make()
        except Exception as exc:  # report and continue
            rows[name] = {"error": repr(exc)}
            continue
        row = {}
        try:
            row["step_us"] = per_sample_step(p)
        except Exception as exc:
            row["step_error"] = repr(exc)
        try:
            p.reset()
            t, _ = best_of(lambda: p.filter(x))
            row["filter_us"] = t / n * 1e6
        except Exception as exc:
            row["filter_error"] = repr(exc)
        rows[name] = row
    try:
        from phaser_ros.core.variable_phaser import VariablePhaser
        table = ([0.2, 0.8, 1.4], [1.5, 3.0, 4.0])
        for est in ("loop", "instantaneous"):
            name = f"VariablePhaser(order 4, {est})"
            try:
                vp = VariablePhaser(table, (0.05, 20.0), 4, fs, estimator=est)
                rows[name] = {"step_us": per_sample_step(vp, two_args=True)}
            except Exception as exc:
                rows[name] = {"error": repr(exc)}
    except ImportError as exc:  # pragma: no cover
        rows["VariablePhaser"] = {"error": f"unavailable: {exc}"}
    return {"rows": rows, "budget_us_at_1kHz": 1e6 / fs}


def bench_controllers(quick):
    """Per-step cost (us) of the controller node's modes on the shipped design."""
    from phaser_ros.core.design import ControllerConfig, make_controller
    from phaser_ros.core.inverse import GridEverett, PreisachModel
    from phaser_ros.ros import defaults

    cfg = ControllerConfig.from_ros_params(dict(defaults.CONTROLLER))
    lo, hi = cfg.command_min, cfg.command_max
    n_grid = 24
    dens = np.tril(np.full((n_grid, n_grid), 0.4 / n_grid))
    model = PreisachModel(GridEverett(lo, hi, dens), 1.0)
    fs = cfg.rate_hz
    n = 3000 if quick else 20000
    k = np.arange(n)
    r = (2.0 * np.sin(2 * np.pi * 1.0 * k / fs) + 0.3 * np.sin(2 * np.pi * 7.0 * k / fs)).tolist()
    y = [0.98 * v for v in r]
    rows = {}
    base = _Null().step
    t, _ = best_of(lambda: [base(a) for a in r])
    rows["null step (baseline)"] = t / n * 1e6
    for mode in ("gain_only", "fixed", "variable", "feedforward_fixed", "feedforward_variable",
                 "inverse_preisach", "inverse_preisach_fixed", "inverse_preisach_variable"):
        def run(mode=mode):
            ctl = make_controller(cfg, mode=mode, model=model)
            ctl.reset(0.0, 0.0)
            step = ctl.step
            t0 = time.perf_counter()
            for a, b in zip(r, y):
                step(a, b)
            return time.perf_counter() - t0
        rows[mode] = min(run() for _ in range(3)) / n * 1e6
    return {"rows": rows, "budget_us_at_1kHz": 1e6 / fs,
            "structure": f"K {cfg.loop_gain:.4g}, integral {cfg.integral_hz:.4g} Hz, notch "
                         f"{cfg.notch_hz:.4g} Hz, lag {cfg.lag_hz:.4g} Hz x{cfg.lag_ratio:g}"}


def bench_measures(quick):
    from phaser_ros.core.measures import LoopMeasureAccumulator, loop_measures

    fs = 1000.0
    n = 10 ** 6
    rng = np.random.default_rng(0)
    t = np.arange(n) / fs
    # ~1000 loops, amplitude varying, light noise; output: lagged, saturating
    u = (1.0 + 0.3 * np.sin(2 * np.pi * t / 97.0)) * np.sin(2 * np.pi * 1.0 * t)
    u = u + 1e-3 * rng.standard_normal(n)
    y = np.tanh(1.5 * np.roll(u, 40)) + 2e-3 * rng.standard_normal(n)
    dead_band = 0.01
    t_batch, res = best_of(lambda: loop_measures(u, y, fs, dead_band), repeat=5)
    out = {"samples": n, "loops": len(res), "batch_s": t_batch, "target_s": 0.2,
           "batch_meets_target": t_batch <= 0.2}
    n_stream = n // 10 if quick else n
    ul, yl = u[:n_stream].tolist(), y[:n_stream].tolist()

    def stream():
        acc = LoopMeasureAccumulator(fs, dead_band)
        push = acc.push
        return [r for a, b in zip(ul, yl) if (r := push(a, b)) is not None]

    t_stream, sres = best_of(stream, repeat=1)
    ref = loop_measures(u[:n_stream], y[:n_stream], fs, dead_band)
    same = len(ref) == len(sres) and all(
        (a.start, a.turn, a.end) == (b.start, b.turn, b.end)
        and max(abs(a.L - b.L), abs(a.M - b.M), abs(a.lag_deg - b.lag_deg)) <= 1e-12
        for a, b in zip(ref, sres))
    out.update({
        "stream_samples": n_stream,
        "stream_s": t_stream,
        "stream_us_per_push": t_stream / n_stream * 1e6,
        "stream_equals_batch": bool(same),
        "batch_us_per_sample": t_batch / n * 1e6,
        "speedup_batch_vs_stream": (t_stream / n_stream) / (t_batch / n),
    })
    return out


def bench_middleware(quick):
    """us per publish / take: typed rclpy message (baseline) vs the nodes' CDR bytes, same run."""
    try:
        from phaser_ros.ros.runtime import configure_middleware

        # a publish/take micro-benchmark: it needs no network (an unset range is SUBNET)
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        configure_middleware()  # the nodes' Fast DDS profile (before rclpy.init)
        import rclpy
        from rclpy.context import Context

        from msg_defs.msg import ControllerState, StampedScalar
        from phaser_ros.ros.direct import DirectSubscription
        from phaser_ros.ros.qos import CONTROL_QOS, STATE_QOS
        from phaser_ros.ros.stamps import set_stamp
        from phaser_ros.ros.wire import CdrWriter
    except Exception as exc:  # noqa: BLE001 - reported, not fatal
        return {"error": f"middleware bench skipped: {exc!r}"}
    n = 300 if quick else 3000
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f"bench_core_{os.getpid()}", context=ctx)
    rows = {}
    try:
        topic = f"/phaser_ros_bench_core_{os.getpid()}"
        pubs, subs = {}, {}
        for name, typ, qos in (("cmd", StampedScalar, CONTROL_QOS),
                               ("state", ControllerState, STATE_QOS)):
            pubs[name] = node.create_publisher(typ, f"{topic}/{name}", qos)
            subs[name] = {d: DirectSubscription(node, typ, f"{topic}/{name}", qos, decode=d)
                          for d in (False, True)}
        end = time.monotonic() + 20.0
        while any(p.get_subscription_count() < 2 for p in pubs.values()):
            if time.monotonic() > end:
                raise RuntimeError("the bench's own readers never matched")
            time.sleep(0.01)

        cmd, state = StampedScalar(), ControllerState()
        cmd_pack = CdrWriter(StampedScalar).bind(**{"header.frame_id": ""}).pack
        state_pack = CdrWriter(ControllerState).bind(
            **{"header.frame_id": "", "mode": "variable"}).pack
        ns0 = time.time_ns()

        def typed_cmd(k):  # the nodes' code before phaser_ros.ros.wire
            cmd.value = 0.001 * k
            set_stamp(cmd.header, ns0 + k)
            pubs["cmd"].publish(cmd)

        def ours_cmd(k):
            sec, nsec = divmod(ns0 + k, 1_000_000_000)
            pubs["cmd"].publish(cmd_pack(sec, nsec, 0.001 * k))

        def typed_state(k):
            s = state
            set_stamp(s.header, ns0 + k)
            x = 0.001 * k
            s.reference, s.feedback, s.error, s.output = x, x, 0.0, x
            s.phaser_angle_deg, s.magnitude, s.saturated, s.enabled = 30.0, x, False, True
            s.mode, s.cycle, s.cycle_period_us, s.compute_time_us = "variable", k, 1000.0, 40.0
            s.period_error_us, s.overruns, s.latency_us, s.rejected_setpoints = 0.0, 0, 200.0, 0
            pubs["state"].publish(s)

        def ours_state(k):
            sec, nsec = divmod(ns0 + k, 1_000_000_000)
            x = 0.001 * k
            pubs["state"].publish(state_pack(sec, nsec, x, x, 0.0, x, 30.0, x, False, True, k,
                                             1000.0, 40.0, 0.0, 0, 200.0, 0))

        def per_call_us(fn):
            best = float("inf")
            for _ in range(3):  # best of 3 blocks, the two variants interleaved by block
                t0 = time.perf_counter()
                for k in range(n):
                    fn(k)
                best = min(best, (time.perf_counter() - t0) / n * 1e6)
                for pair in subs.values():
                    for sub in pair.values():
                        sub.drain(lambda m: None, limit=10**6)
            return best

        for label, typed, ours in (("publish StampedScalar (command, displacement)", typed_cmd,
                                    ours_cmd),
                                   ("publish ControllerState (controller_state)", typed_state,
                                    ours_state)):
            t_us, o_us = per_call_us(typed), per_call_us(ours)
            rows[label] = {"typed_us": t_us, "ours_us": o_us, "ratio": o_us / t_us}

        def take_us(sub):
            times = []
            for k in range(max(100, n // 6)):
                ours_cmd(k)
                sub.wait(0.05)
                t0 = time.perf_counter()
                m = sub.take()
                m.value, m.header.stamp.sec  # noqa: B018 - the fields the loop reads
                times.append(time.perf_counter() - t0)
                for other in subs["cmd"].values():
                    other.drain(lambda m: None)
            return float(np.median(times)) * 1e6

        t_us, o_us = take_us(subs["cmd"][False]), take_us(subs["cmd"][True])
        rows["take StampedScalar (displacement, command)"] = {"typed_us": t_us, "ours_us": o_us,
                                                             "ratio": o_us / t_us}
    finally:
        for pair in locals().get("subs", {}).values():
            for sub in pair.values():
                sub.destroy()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    return {"rows": rows, "samples": n,
            "transport": os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE", "Fast DDS defaults")}


def main(argv=None, prog=None):
    """Run the core benchmarks, print them (and write ``--json FILE``); return 0."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    ap.add_argument("--quick", action="store_true", help="fewer samples (smoke test)")
    args = ap.parse_args(argv)
    import scipy

    info = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "machine": platform.machine(), "cpus": os.cpu_count(), "quick": args.quick}
    print(f"phaser_ros core bench  (Python {info['python']}, numpy {info['numpy']}, "
          f"{info['cpus']} cpus{', quick' if args.quick else ''})")

    print("\n1. Preisach operator, steps/s")
    pr = bench_preisach(args.quick)
    if "error" in pr:
        print("   ", pr["error"])
    else:
        print(f"   RelayGridPreisach 100x100 ({pr['relays']} relays) baseline: "
              f"{pr['grid_steps_per_s']:12,.0f} steps/s")
        print(f"   stack, grid's relays (TabulatedEverett):      {pr['stack_tabulated_steps_per_s']:12,.0f}"
              f" steps/s  x{pr['speedup_tabulated_vs_grid']:.0f}   max|diff| vs grid "
              f"{pr['max_abs_diff_tabulated_vs_grid']:.1e}")
        print(f"   stack, closed-form GaussianEverett:            {pr['stack_gaussian_steps_per_s']:12,.0f}"
              f" steps/s        max|diff| vs grid {pr['max_abs_diff_gaussian_vs_grid']:.1e}"
              f" (grid discretisation, output range {pr['output_range']:.2f})")
        print(f"   stack Gaussian simulate():                     "
              f"{pr['stack_gaussian_simulate_steps_per_s']:12,.0f} steps/s")

    print("\n2. Phasers, cost per sample (us)   [budget at 1 kHz: 1000 us]")
    phs = bench_phasers(args.quick)
    if "error" in phs:
        print("   ", phs["error"])
    base = phs["rows"]["null step (baseline)"]["step_us"]
    print(f"   {'kind':38s} {'step()':>9s} {'x null':>7s} {'filter()':>9s}")
    for name, row in phs["rows"].items():
        if "error" in row:
            print(f"   {name:38s} error: {row['error']}")
            continue
        st = row.get("step_us")
        fi = row.get("filter_us")
        step_txt = f"{st:9.2f} {st / base:7.1f}" if st is not None else f"{'n/a':>9s} {'':>7s}"
        print(f"   {name:38s} {step_txt} " + (f"{fi:9.3f}" if fi is not None else f"{'n/a':>9s}"))

    print("\n3. Loop measures L/M on 10^6 samples")
    me = bench_measures(args.quick)
    print(f"   batch loop_measures: {me['batch_s']:.3f} s for {me['loops']} loops "
          f"({me['batch_us_per_sample']:.3f} us/sample; target <= {me['target_s']} s: "
          f"{'met' if me['batch_meets_target'] else 'NOT met'})")
    print(f"   baseline, streaming LoopMeasureAccumulator: {me['stream_us_per_push']:.2f} us/push "
          f"({me['stream_s']:.2f} s for {me['stream_samples']} samples), batch is "
          f"x{me['speedup_batch_vs_stream']:.0f} faster; results equal: {me['stream_equals_batch']}")

    print("\n4. Controller step per mode, shipped design (us)   [budget at 1 kHz: 1000 us]")
    ct = bench_controllers(args.quick)
    print(f"   ({ct['structure']})")
    b0 = ct["rows"]["null step (baseline)"]
    for name, us in ct["rows"].items():
        print(f"   {name:38s} {us:9.2f} {us / b0:7.1f} x null, {us / ct['budget_us_at_1kHz']:.2%}"
              " of the budget")

    print("\n5. Middleware per 1 kHz message (us): typed rclpy message (baseline) vs the nodes' "
          "CDR bytes (phaser_ros.ros.wire)")
    mw = bench_middleware(args.quick)
    if "error" in mw:
        print("   ", mw["error"])
    else:
        print(f"   (one reader in this process; transport {Path(mw['transport']).name})")
        print(f"   {'':46s} {'typed':>8s} {'ours':>8s} {'ratio':>6s}")
        for name, row in mw["rows"].items():
            print(f"   {name:46s} {row['typed_us']:8.1f} {row['ours_us']:8.1f} "
                  f"{row['ratio']:6.2f}")

    if args.json:
        Path(args.json).write_text(json.dumps({"info": info, "preisach": pr, "phasers": phs,
                                               "measures": me, "controllers": ct,
                                               "middleware": mw}, indent=2,
                                              default=float) + "\n")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
