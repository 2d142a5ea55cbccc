#!/usr/bin/env python3
"""Print the Markdown table of every node parameter (name, type, default, units,
constraints, live or read-only, description), from the nodes' own ParamSpec
lists -- docs/parameters.md holds this output (a test checks it).

The multi-channel nodes' per-channel parameters are listed once, as
``<channel>.<name>`` (declared once per name in ``channels``), and
``multi_actuator``'s driver parameters as ``<channel>.visa.<name>`` (declared
for a channel whose ``<channel>.driver`` is ``visa``).

Usage: .venv/bin/python tools/param_table.py
"""

import dataclasses
import importlib

from rclpy.parameter import Parameter

from phaser_ros.ros.channels import CHANNELS, channel_specs
from phaser_ros.ros.instrument import driver_specs
from phaser_ros.ros.params import spec_table

#: how the table names a channel
CHANNEL = "<channel>"


def multi_specs(name: str) -> tuple:
    """The parameters of multi-channel node ``name``, per-channel ones under ``<channel>.``."""
    module = importlib.import_module(f"phaser_ros.nodes.{name}")
    channels = dataclasses.replace(CHANNELS, type=Parameter.Type.STRING_ARRAY)
    specs = (channels, *module.NODE_PARAMETERS,
             *channel_specs([CHANNEL], module.CHANNEL_PARAMETERS))
    if name == "multi_actuator":
        specs += driver_specs("visa", prefix=f"{CHANNEL}.")
    return specs


def main() -> None:
    tables = []
    for name in ("actuator", "controller", "monitor", "setpoint"):
        module = importlib.import_module(f"phaser_ros.nodes.{name}")
        tables.append(spec_table(module.PARAMETERS, node=name))
    for name in ("multi_actuator", "multi_controller"):
        tables.append(spec_table(multi_specs(name), node=name))
    header, rule = tables[0].splitlines()[:2]
    rows = [ln for t in tables for ln in t.splitlines()[2:]]
    print("\n".join([header, rule, *rows]))


if __name__ == "__main__":
    main()
