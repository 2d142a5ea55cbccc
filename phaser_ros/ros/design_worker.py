"""Build controllers in a worker process: a live parameter change never holds the loop.

:func:`phaser_ros.core.design.make_controller` designs the lead phasers by
least squares; a 12th- or 16th-order variable phaser takes seconds to tens of
seconds of CPU (seven table angles, each refined). Built in the parameter
callback it blocked the parameter service that long, and the loop thread
waited for the GIL behind it. :class:`DesignWorker` runs each build in a
fresh child process (``python -m phaser_ros.ros.design_worker``: numpy and
scipy only, no rclpy, normal scheduling even when the node runs SCHED_FIFO,
``nice`` 10 so the loops keep the CPU) fed the pickled
:class:`~phaser_ros.core.design.ControllerConfig` on stdin; the child writes
the pickled controller (or the error) on stdout. The node polls
:meth:`DesignWorker.result` from its executor and swaps the controller in
bumplessly. A newer request supersedes (kills) a build still running.
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

__all__ = ["DesignWorker", "BuildResult", "main"]


@dataclass
class BuildResult:
    """Outcome of one build: the controller, or the error text, and how long it took."""

    generation: int
    config: Any
    controller: Any = None
    error: str = ""
    seconds: float = 0.0


class DesignWorker:
    """One build at a time in a child process; the newest request wins.

    Parameters
    ----------
    nice : int
        Nice value of the child (0..19; absolute, never below the parent's own).
    """

    def __init__(self, nice: int = 10) -> None:
        if not 0 <= int(nice) <= 19:
            raise ValueError(f"nice must be in 0..19, got {nice!r}")
        self.nice = int(nice)
        self.generation = 0
        self._lock = threading.Lock()
        self._proc: subprocess.Popen | None = None
        self._result: BuildResult | None = None
        self._thread: threading.Thread | None = None

    @property
    def busy(self) -> bool:
        """A build is running."""
        t = self._thread
        return t is not None and t.is_alive()

    def submit(self, config) -> int:
        """Start building ``config`` (superseding any running build); return its generation."""
        with self._lock:
            self.generation += 1
            gen = self.generation
            self._kill_locked()
            self._result = None
            # its own session, so its own scheduler autogroup: a node that leads its session
            # weights its autogroup at the loop's nice value, and a design sharing that weight
            # (a second of imports, then the design) held the actuator's loop off for 61 ms
            proc = subprocess.Popen(
                [sys.executable, "-m", "phaser_ros.ros.design_worker", str(self.nice)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                start_new_session=True)
            self._proc = proc
        thread = threading.Thread(target=self._wait, args=(proc, gen, config),
                                  name="design-worker", daemon=True)
        self._thread = thread
        thread.start()
        return gen

    def _wait(self, proc: subprocess.Popen, gen: int, config) -> None:
        t0 = time.monotonic()
        try:
            out, err = proc.communicate(pickle.dumps(config))
        except (OSError, ValueError) as exc:  # killed / pipes closed by a newer submit
            out, err = b"", str(exc).encode()
        seconds = time.monotonic() - t0
        if proc.returncode == 0:
            try:
                ok, payload = pickle.loads(out)
            except Exception as exc:  # noqa: BLE001 - a broken reply is an error result
                ok, payload = False, f"unreadable worker reply: {exc!r}"
        else:
            ok, payload = False, (f"design worker exited with {proc.returncode}: "
                                  + err.decode(errors="replace")[-2000:])
        result = BuildResult(gen, config, seconds=seconds)
        if ok:
            result.controller = payload
        else:
            result.error = str(payload)
        with self._lock:
            if gen == self.generation:  # superseded builds are dropped
                self._result = result

    def result(self) -> BuildResult | None:
        """The finished build of the newest request (once), or None."""
        with self._lock:
            r, self._result = self._result, None
            return r

    def _kill_locked(self) -> None:
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()
        self._proc = None

    def close(self) -> None:
        """Kill a running build (node shutdown)."""
        with self._lock:
            self.generation += 1
            self._kill_locked()


def main(argv=None) -> int:
    """Child side: read a pickled ControllerConfig on stdin, write (ok, controller | error)."""
    argv = sys.argv[1:] if argv is None else argv
    # a child inherits its parent thread's policy: a node run with SCHED_FIFO would design
    # at real-time priority, holding a CPU against the loops for the whole design
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    if argv:  # absolute: a node that raised its weight (nice < 0) must not pass it on
        os.setpriority(os.PRIO_PROCESS, 0, max(os.getpriority(os.PRIO_PROCESS, 0),
                                               int(argv[0])))
    from phaser_ros.core.design import make_controller

    config = pickle.loads(sys.stdin.buffer.read())
    try:
        reply = (True, make_controller(config))
    except ValueError as exc:
        reply = (False, str(exc))
    sys.stdout.buffer.write(pickle.dumps(reply))
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
