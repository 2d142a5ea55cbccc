#!/usr/bin/env python3
"""Print the Markdown table of every node parameter (name, type, default, units,
constraints, live or read-only, description), from the nodes' own ParamSpec
lists -- docs/parameters.md holds this output (a test checks it).

Usage: .venv/bin/python tools/param_table.py
"""

import importlib

from phaser_ros.ros.params import spec_table


def main() -> None:
    tables = []
    for name in ("actuator", "controller", "monitor", "setpoint"):
        module = importlib.import_module(f"phaser_ros.nodes.{name}")
        tables.append(spec_table(module.PARAMETERS, node=name))
    header, rule = tables[0].splitlines()[:2]
    rows = [ln for t in tables for ln in t.splitlines()[2:]]
    print("\n".join([header, rule, *rows]))


if __name__ == "__main__":
    main()
