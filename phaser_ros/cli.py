"""``phaser-ros``: the project's command line.

Each sub-command lives in its own module and is imported only when it is
called, so ``phaser-ros reproduce`` needs numpy/scipy only, never rclpy.

Sub-commands
------------
reproduce   the paper's two experiments offline (no ROS)
demo        the closed-loop demo over ROS 2 (actuator, controller, monitor,
            setpoint as separate processes)
node NAME   run one node (actuator, controller, monitor, setpoint, multi_actuator,
            multi_controller, multi_monitor) with
            ``--ros-args ...`` passed through
"""

from __future__ import annotations

import importlib
import sys

__all__ = ["main"]

#: sub-command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "reproduce": ("phaser_ros.apps.reproduce", "reproduce the paper's SMA and PZT experiments offline"),
    "demo": ("phaser_ros.apps.demo", "closed-loop demo on the simulated actuator over ROS 2"),
    "record": ("phaser_ros.bag.record", "record the graph's topics to a rosbag2 bag (MCAP/sqlite3)"),
    "play": ("phaser_ros.bag.play", "replay a rosbag2 bag with its timing (optionally /clock)"),
    "analyze": ("phaser_ros.bag.analyze", "offline L, M and lag per loop from a rosbag2 bag"),
    "bench": ("phaser_ros.apps.bench", "benchmarks: loop (vs create_timer baseline), core"),
    "identify": ("phaser_ros.apps.identify",
                 "identify an actuator (over ROS, from a bag, or offline) and write a controller YAML"),
    "compare": ("phaser_ros.apps.compare",
                "gain_only vs fixed vs variable phaser vs inverse-Preisach feed-forward"),
    "emulator": ("phaser_ros.emulator.cli",
                 "serve the simulated transducer as an instrument (TCP, pty) with fault injection"),
}

#: node name -> module with a ``main(args)`` entry point
NODES: dict[str, str] = {
    "actuator": "phaser_ros.nodes.actuator",
    "controller": "phaser_ros.nodes.controller",
    "monitor": "phaser_ros.nodes.monitor",
    "setpoint": "phaser_ros.nodes.setpoint",
    "multi_actuator": "phaser_ros.nodes.multi_actuator",
    "multi_controller": "phaser_ros.nodes.multi_controller",
    "multi_monitor": "phaser_ros.nodes.multi_monitor",
}


def usage(prog: str, what: str, commands: dict[str, tuple[str, str]],
          extra: tuple[str, ...] = ()) -> str:
    """The help text of a dispatcher: ``usage: PROG <what> [options]`` and one line per command."""
    width = max(len(n) for n in commands) + 1
    lines = [f"usage: {prog} <{what}> [options]", "", f"{what}s:"]
    lines += [f"  {name:<{width}} {text}" for name, (_, text) in commands.items()]
    lines += [*extra, "", f"'{prog} <{what}> --help' describes each {what}."]
    return "\n".join(lines)


def dispatch(prog: str, what: str, commands: dict[str, tuple[str, str]],
             argv: list[str] | None, pass_prog: bool = False,
             extra: tuple[str, ...] = ()) -> int:
    """Run ``commands[argv[0]]``'s ``main(argv[1:])`` (imported only then); return its exit code.

    No argument: the usage on stdout, exit 2; ``-h``/``--help``/``help``: the
    same, exit 0; an unknown command: one line and the usage on stderr, exit 2.
    ``pass_prog`` hands ``prog='PROG NAME'`` to the command's ``main``.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    text = usage(prog, what, commands, extra)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(text)
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in commands:
        print(f"{prog}: unknown {what} {name!r}\n\n{text}", file=sys.stderr)
        return 2
    module = importlib.import_module(commands[name][0])
    result = module.main(rest, prog=f"{prog} {name}") if pass_prog else module.main(rest)
    return int(result or 0)


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``phaser-ros <command> ...``; return the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "node":
        rest = argv[1:]
        if not rest or rest[0] not in NODES:
            got = rest[0] if rest else "nothing"
            print(f"phaser-ros node: expected one of {', '.join(NODES)}, got {got!r}",
                  file=sys.stderr)
            return 2
        module = importlib.import_module(NODES[rest[0]])
        # rclpy parses --ros-args itself; pass the node's own argv through.
        result = module.main([f"phaser-ros-{rest[0]}", *rest[1:]])
        return int(result or 0)
    node_line = f"  {'node NAME':<10} run one ROS 2 node: {', '.join(NODES)}"
    return dispatch("phaser-ros", "command", COMMANDS, argv, extra=(node_line,))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
