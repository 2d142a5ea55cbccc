"""``phaser-ros bench``: benchmarks of the control loop over ROS 2 and of the numerical core.

Sub-commands
------------
loop   the controller's fixed-rate loop against a plain ``create_timer``
       baseline, both closing the loop on the simulated actuator over ROS 2
       (:mod:`phaser_ros.apps.bench.loop`)
core   Preisach, phaser and loop-measure micro-benchmarks, no ROS
       (:mod:`phaser_ros.apps.bench.core`)
soak   the whole graph at 1 kHz for N minutes: RSS growth, overruns, rejected
       inputs per node, crashes (:mod:`phaser_ros.apps.bench.soak`)
stall  CLI use beside the loops, per discovery range and transport setting:
       the longest loop period, shared memory in use or not
       (:mod:`phaser_ros.apps.bench.stall`)
instrument  the loop through the instrument emulator (``driver:=visa``) against
       the ``sim`` driver: rates, latency, M (:mod:`phaser_ros.apps.bench.instrument`)
"""

from __future__ import annotations

import sys

__all__ = ["main", "COMMANDS"]

#: sub-command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "loop": ("phaser_ros.apps.bench.loop",
             "fixed-rate controller loop vs create_timer baseline over ROS 2"),
    "core": ("phaser_ros.apps.bench.core",
             "Preisach steps/s, phaser cost per sample, L/M over 10^6 samples"),
    "soak": ("phaser_ros.apps.bench.soak",
             "whole graph at 1 kHz for --minutes N: RSS growth, overruns, rejected inputs"),
    "stall": ("phaser_ros.apps.bench.stall",
              "CLI use beside the loops per discovery range / transports: max loop period"),
    "instrument": ("phaser_ros.apps.bench.instrument",
                   "the loop through the instrument emulator (driver visa) vs the sim driver"),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``phaser-ros bench loop|core|soak|stall ...``; return the exit code."""
    from phaser_ros.cli import dispatch

    return dispatch("phaser-ros bench", "benchmark", COMMANDS, argv, pass_prog=True)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
