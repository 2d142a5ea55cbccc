"""``phaser-ros emulator``: serve the simulated transducer as an instrument on TCP and a pty.

Prints one line when it listens (``emulator: instrument TCPIP::127.0.0.1::PORT::SOCKET
control PORT pty /dev/pts/N``, flushed) and runs until SIGINT/SIGTERM or
``--seconds``. Faults at run time: one line per command on the control
port (``printf 'silence 200\\n' | nc 127.0.0.1 CONTROL``), or scheduled with
``--fault SECONDS:COMMAND`` (``--fault 5:garble 50``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from phaser_ros.core.transducer import PRESETS

from .server import EmulatorServer, InstrumentEmulator

__all__ = ["main", "parse_fault"]


def parse_fault(text: str) -> tuple[float, str]:
    """``"5:silence 200"`` -> ``(5.0, "silence 200")``; ValueError naming the text."""
    at, sep, what = text.partition(":")
    try:
        t = float(at)
    except ValueError:
        t = float("nan")
    if not sep or not what.strip() or not t >= 0.0 or t == float("inf"):
        raise argparse.ArgumentTypeError(
            f"--fault {text!r}: expected SECONDS:COMMAND, e.g. '5:silence 200'")
    return t, what.strip()


def main(argv: list[str] | None = None, prog: str = "phaser-ros emulator") -> int:
    """Run the emulator; return the exit code."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="piezo")
    ap.add_argument("--rate-hz", type=float, default=0.0,
                    help="plant rate: one set command = one sample (default: the preset's)")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=5025, help="instrument TCP port (0: a free one)")
    ap.add_argument("--control-port", type=int, default=0,
                    help="fault-injection TCP port (0: a free one, -1: none)")
    ap.add_argument("--no-pty", action="store_true", help="no pseudo-terminal")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="reply delay (ms)")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="uniform reply jitter (ms)")
    ap.add_argument("--noise-std", type=float, default=0.0, help="sensor noise (output units)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--fault", type=parse_fault, action="append", default=[],
                    metavar="SECONDS:COMMAND",
                    help="inject a control command SECONDS after start (repeatable)")
    ap.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: never)")
    ap.add_argument("--nice", type=int, default=-20,
                    help="nice value of the emulator's threads (default -20, the loop nodes' "
                         "default: the instrument stands for hardware, not for one more process "
                         "competing with the loop for the CPU); refused without the privilege")
    ap.add_argument("--stats", action="store_true", help="print the counters as JSON at exit")
    args = ap.parse_args(argv)
    try:
        emu = InstrumentEmulator(args.preset, rate_hz=args.rate_hz or None,
                                 noise_std=args.noise_std, seed=args.seed,
                                 delay_ms=args.delay_ms, jitter_ms=args.jitter_ms)
        server = EmulatorServer(emu, host=args.host, port=args.port,
                                control_port=args.control_port, pty=not args.no_pty)
    except (ValueError, OSError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    for _, what in args.fault:  # check each scheduled command before starting
        if what.split()[0].lower() not in ("delay", "silence", "stall", "garble", "drop", "clear"):
            print(f"{prog}: --fault {what!r}: unknown fault", file=sys.stderr)
            server.close()
            return 2
    from phaser_ros.ros.loop import set_autogroup_nice, set_nice  # numpy only, no rclpy

    sched = f"{set_nice(args.nice)}, {set_autogroup_nice(args.nice)}"  # before the threads start
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    server.start()
    if args.fault:
        server.run_schedule(args.fault)
    print(f"emulator: instrument {server.resource} control {server.control_port} "
          f"pty {server.pty_path or '-'} preset {emu.preset} rate {emu.rate_hz:g} Hz ({sched})",
          flush=True)
    done.wait(args.seconds if args.seconds > 0 else None)
    server.close()
    if args.stats:
        print(json.dumps(emu.stats()), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
