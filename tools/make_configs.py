#!/usr/bin/env python3
"""Write config/<preset>.yaml and phaser_ros/ros/defaults.py from the core's design procedure.

For each transducer preset: identify the simulated plant by stepped sine
(in-band amplitudes x frequencies, plus margin runs up to Nyquist, as
``phaser-ros reproduce`` does), run
:func:`phaser_ros.core.design.design_controller` (the paper's Sec. VIII-C
procedure) with the ROS loop's extra delay in the margins, and write a ROS 2 parameter file for the four nodes
(``ros2 run phaser_ros <node> --ros-args --params-file config/<preset>.yaml``,
or the launch file). The controller node's built-in defaults
(:mod:`phaser_ros.ros.defaults`) are the design for ``DEFAULT_PRESET``.

Usage: ``python tools/make_configs.py [--check]`` (``--check``: exit 1 if the
files on disk differ from what the design gives now, write nothing).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from phaser_ros.core.design import design_controller  # noqa: E402
from phaser_ros.core.transducer import PRESETS  # noqa: E402

DEFAULT_PRESET = "piezo"

#: the setpoint node's default signal per preset (plant output units, Hz)
SIGNALS = {"piezo": dict(kind="sine", amplitude=3.0, frequency_hz=1.0, offset=0.0),
           "sma": dict(kind="sine", amplitude=0.3, frequency_hz=0.1, offset=-0.05)}

#: accepted setpoint range per preset (plant output units): the output the
#: driver's command limit can reach, rounded inwards
SETPOINT_LIMITS = {"piezo": (-6.0, 6.0), "sma": (-0.68, 0.55)}


#: loop delay over DDS beyond the one sample the core's design assumes (s):
#: displacement transport + wait for the controller's tick + command transport +
#: wait for the actuator's tick (two unsynchronized 1 kHz loops, ~0.5 ms
#: transport each way) -- measured 1-2 samples, with margin for jitter
EXTRA_DELAY_S = 0.003


def delayed(response, delay_s: float):
    """``response`` seen through a pure delay ``delay_s`` (phase - 360 f d)."""
    f = np.asarray(response.frequencies_hz, dtype=float)
    return dataclasses.replace(
        response, phase_deg=np.asarray(response.phase_deg) - 360.0 * f[None, :] * delay_s)


def design(preset: str, extra_delay_s: float = EXTRA_DELAY_S):
    """Identify ``preset`` and return its ControllerConfig.

    Identification and design choices are those of ``phaser-ros reproduce``
    (:func:`phaser_ros.reproduce.identify`, and the operating range and mode
    of :func:`phaser_ros.reproduce.design_for`). In addition the stability
    margins are taken on the identified responses behind ``extra_delay_s`` of
    pure delay (the ROS loop's transport and sampling delay), so the loop
    stays stable over DDS; the phase-lag table comes from the plant alone.
    """
    from phaser_ros.reproduce import FULL, identify

    info = PRESETS[preset]
    resp, loop = identify(preset, FULL)
    margins = [loop]
    if extra_delay_s > 0:
        margins += [delayed(resp, extra_delay_s), delayed(loop, extra_delay_s)]
    tests = tuple(float(f) for f in info.test_frequencies_hz)
    if preset == "sma":
        config = design_controller(resp, info, loop_responses=margins,
                                   operating_hz=(min(tests), max(tests)), mode="fixed")
    else:
        f_lo, f_hi = (float(v) for v in FULL.fig18_hz)
        config = design_controller(resp, info, loop_responses=margins,
                                   operating_hz=(min(f_lo, min(tests)), max(f_hi, max(tests))))
    config.notes["ros_extra_loop_delay_s"] = extra_delay_s
    return config


def _yaml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        text = repr(v)
        return text if ("." in text or "e" in text or "inf" in text) else text + ".0"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_yaml_value(x) for x in v) + "]"
    return '"' + str(v) + '"'


def _node_yaml(node: str, params: dict) -> str:
    lines = [f"{node}:", "  ros__parameters:"]
    lines += [f"    {k}: {_yaml_value(v)}" for k, v in params.items()]
    return "\n".join(lines) + "\n"


def config_yaml(preset: str, config) -> str:
    """The parameter file of all four nodes for ``preset``."""
    info = PRESETS[preset]
    lo, hi = SETPOINT_LIMITS[preset]
    rate = float(config.rate_hz)
    head = (f"# phaser_ros parameters for the {preset!r} preset: written by tools/make_configs.py\n"
            "# from phaser_ros.core.design.design_controller (do not edit by hand).\n"
            f"# {info.description}\n")
    controller = config.to_yaml("controller")
    # the controller node's own parameters, after the designed ones
    controller += "".join(f"    {k}: {_yaml_value(v)}\n" for k, v in {
        "setpoint_min": float(lo), "setpoint_max": float(hi),
        "displacement_timeout_s": 0.05, "safe_command": 0.0}.items())
    return "\n".join([
        head,
        _node_yaml("actuator", {"preset": preset, "rate_hz": rate, "noise_std": 0.0}),
        controller,
        _node_yaml("monitor", {"sample_rate_hz": rate, "expected_rate_hz": rate}),
        _node_yaml("setpoint", {"rate_hz": rate, **SIGNALS[preset]}),
    ])


def defaults_py(preset: str, config) -> str:
    """Source of phaser_ros/ros/defaults.py for ``preset``."""
    params = config.to_ros_params("controller")["controller"]["ros__parameters"]
    lo, hi = SETPOINT_LIMITS[preset]
    lines = [
        '"""Built-in parameter defaults of the controller node: the design for the default preset.',
        "",
        "Generated by ``tools/make_configs.py`` from",
        ":func:`phaser_ros.core.design.design_controller`; do not edit by hand.",
        '"""',
        "",
        f"PRESET = {preset!r}",
        "",
        "#: ControllerConfig fields -> value (the controller node's parameter defaults)",
        "CONTROLLER = {",
    ]
    lines += [f"    {k!r}: {v!r}," for k, v in params.items()]
    lines += [
        "}",
        "",
        "#: the controller node's accepted setpoint range (plant output units)",
        f"SETPOINT_LIMITS = ({float(lo)!r}, {float(hi)!r})",
        "",
        "#: the design's bookkeeping (margins, identified lags) is in the YAML's comments",
        f"CONFIG_FILE = 'config/{preset}.yaml'",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="compare, do not write")
    ap.add_argument("--extra-delay-ms", type=float, default=EXTRA_DELAY_S * 1e3,
                    help="loop delay beyond one sample for the margins (default %(default)g)")
    args = ap.parse_args(argv)
    outputs: dict[Path, str] = {}
    for preset in PRESETS:
        config = design(preset, args.extra_delay_ms * 1e-3)
        outputs[REPO / "config" / f"{preset}.yaml"] = config_yaml(preset, config)
        if preset == DEFAULT_PRESET:
            outputs[REPO / "phaser_ros" / "ros" / "defaults.py"] = defaults_py(preset, config)
        print(f"{preset}: mode {config.mode}, K {config.loop_gain:.4g}, kff "
              f"{config.feedforward_gain:.4g}, angle {config.angle_deg:.3f} deg, "
              f"band {config.band_hz} Hz")
    stale = []
    for path, text in outputs.items():
        old = path.read_text() if path.exists() else None
        if old != text:
            stale.append(path)
            if not args.check:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(text)
        print(f"{'differs' if old != text else 'same'}: {path.relative_to(REPO)}")
    return 1 if (args.check and stale) else 0


if __name__ == "__main__":
    sys.exit(main())
