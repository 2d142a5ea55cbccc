"""``phaser-ros identify --channel NAME ...``: the channels of a multi-channel actuator.

Each chosen channel of a ``multi_actuator`` node (``--channel x y``, or
``--channel all``) is identified in turn as ``identify`` identifies a
single-channel actuator (the same plan, protocol, checks and design,
:mod:`phaser_ros.apps.identify`), the other channels held at their
``safe_command`` meanwhile: the commands are ``ChannelValues`` with every
other value at rest, and the channel's displacement and applied-command echo
are its values of the actuator's ``ChannelValues``
(:class:`phaser_ros.ros.identifier.RosIdentifier` ``channel``).

Read from the actuator node (``--actuator-node``, its parameter services):
``channels``, ``rate_hz`` (0: the presets' rate), and per channel
``preset`` (the plan's and the design's preset when its ``driver`` is
``sim``; another driver is an unknown actuator: give ``--preset`` or the
plan), ``safe_command`` (the others' rest) and ``command_limit`` (0: the
preset's; the amplitude limit and the design's command limit unless given).

Written, when every chosen channel has a design: one ``multi_controller``
parameter file (``--out``; an existing file's ``multi_controller`` section
is updated: the identified channels replaced, the others kept), each channel's
design as its ``<channel>.*`` parameters (the single-channel YAML's
``ros__parameters`` but the node's ``rate_hz``), and beside it each
channel's identification ``OUT.<channel>.identification.json`` (its
``model_file`` for the ``inverse_preisach*`` modes); ``--plots DIR`` writes
``DIR/<channel>/``. A channel refused or aborted writes no parameter file
(exit 1, or 3 for an abort); the other channels' JSON stay written.
"""

from __future__ import annotations

import copy
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.actuator_id import IdentificationError, analyse

__all__ = ["ActuatorChannels", "read_parameters", "read_actuator", "multi_controller_params",
           "write_multi_controller_yaml", "identify_channels"]


@dataclass
class ActuatorChannels:
    """What the multi-channel actuator node says about its channels."""

    node: str
    names: list[str]
    rate_hz: float  # 0: the presets' rate
    presets: dict[str, str]
    drivers: dict[str, str]
    safe: dict[str, float]
    limits: dict[str, float]  # 0: the preset's


def read_parameters(node: str, names: list[str], timeout_s: float) -> dict[str, Any]:
    """``node``'s parameters ``names`` (None: not declared), through its parameter services.

    Raises
    ------
    IdentificationError
        No such node answering within ``timeout_s``.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from ..ros.client import GraphClient, ServiceTimeout
    from ..ros.runtime import make_executor

    target = node if node.startswith("/") else f"/{node}"
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        probe = rclpy.create_node("identify_parameters_probe", context=ctx)
        ex = make_executor(context=ctx)
        ex.add_node(probe)
        try:
            return GraphClient(probe, ex).get_parameters(target, names, timeout_s=timeout_s)
        except ServiceTimeout:
            raise IdentificationError(
                f"no actuator node: {target}/get_parameters did not answer within "
                f"{timeout_s:g} s (is {node} running on this ROS_DOMAIN_ID? --actuator-node "
                "names it)") from None
        finally:
            probe.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def read_actuator(node: str, timeout_s: float) -> ActuatorChannels:
    """Read ``node``'s channels and their parameters through its parameter services.

    Raises
    ------
    IdentificationError
        No such node answering within ``timeout_s``, or no ``channels``.
    """
    target = node if node.startswith("/") else f"/{node}"
    try:
        top = read_parameters(target, ["channels", "rate_hz"], timeout_s)
    except IdentificationError as exc:
        raise IdentificationError(str(exc).replace("no actuator node", "no multi-channel "
                                                   "actuator")) from None
    names = [str(n) for n in (top["channels"] or [])]
    if not names:
        raise IdentificationError(f"{target} has no 'channels' parameter: not a multi-channel "
                                  "actuator (multi_actuator)")
    per = read_parameters(target, [f"{c}.{k}" for c in names
                                   for k in ("preset", "driver", "safe_command",
                                             "command_limit")], timeout_s)
    return ActuatorChannels(
        target, names, float(top["rate_hz"] or 0.0),
        {c: str(per[f"{c}.preset"] or "") for c in names},
        {c: str(per[f"{c}.driver"] or "sim") for c in names},
        {c: float(per[f"{c}.safe_command"] or 0.0) for c in names},
        {c: float(per[f"{c}.command_limit"] or 0.0) for c in names})


def multi_controller_params(channels: list[str], rate_hz: float, designs: dict[str, Any],
                            base: dict | None = None) -> dict:
    """The ``multi_controller`` parameter document: ``channels``, ``rate_hz`` and each
    design's ``ros__parameters`` but ``rate_hz`` under its channel's key.

    ``base``: an existing document whose ``multi_controller`` section is
    updated (its other channels and node parameters kept).
    """
    doc = copy.deepcopy(base) if base else {}
    section = doc.setdefault("multi_controller", {}).setdefault("ros__parameters", {})
    section["channels"] = list(channels)
    section["rate_hz"] = float(rate_hz)
    for name, cfg in designs.items():
        params = dict(cfg.to_ros_params("controller")["controller"]["ros__parameters"])
        params.pop("rate_hz", None)
        section[name] = params
    return doc


#: plain scalars a YAML 1.1 parser (the ROS 2 parameter parser) reads as booleans or null
_YAML11_SPECIAL = re.compile(r"^(y|Y|n|N|yes|Yes|YES|no|No|NO|true|True|TRUE|false|False|FALSE"
                             r"|on|On|ON|off|Off|OFF|null|Null|NULL|~|)$")


def write_multi_controller_yaml(path: str, doc: dict, header: str = "") -> None:
    """Write ``doc`` as a ROS 2 parameter file: channel names, and every string a YAML 1.1
    parser would not read as a string (a bare ``y`` is true to it), double-quoted."""
    import yaml

    names = {str(c) for c in doc["multi_controller"]["ros__parameters"]["channels"]}

    class _Dumper(yaml.SafeDumper):
        pass

    def _str(dumper, value: str):
        quote = value in names or bool(_YAML11_SPECIAL.match(value))
        return dumper.represent_scalar("tag:yaml.org,2002:str", value,
                                       style='"' if quote else None)

    _Dumper.add_representer(str, _str)
    text = yaml.dump(doc, Dumper=_Dumper, sort_keys=False, default_flow_style=None, width=100)
    Path(path).write_text(header + text, encoding="utf-8")


def _existing(path: str | None) -> dict | None:
    """The multi_controller parameter file ``--out`` already holds (None if there is none)."""
    if not path or not Path(path).exists():
        return None
    from .identify import read_params_yaml

    return read_params_yaml(path, "--out")


def identify_channels(args) -> int:
    """``identify --channel ...``: see the module docstring; the exit code (as ``identify``)."""
    from ..core.transducer import PRESETS
    from . import identify as I

    if args.from_bag or args.offline:
        print("phaser-ros identify: --channel identifies a running multi-channel actuator; "
              "for a channel's bag use --from-bag DIR/<channel> --command-topic "
              "<channel>/command --displacement-topic <channel>/displacement --applied-topic "
              "<channel>/command_applied", file=sys.stderr)
        return 2
    if args.params_file:
        print("phaser-ros identify: --params-file is for a single-channel controller; with "
              "--channel the limits come from the actuator's channels", file=sys.stderr)
        return 2
    t_start = time.monotonic()
    try:
        base = _existing(args.out)
        info = read_actuator(args.actuator_node or "multi_actuator", args.discovery_timeout_s)
    except (IdentificationError, ValueError) as exc:
        print(f"phaser-ros identify: {exc}", file=sys.stderr)
        return 2
    chosen = info.names if args.channel == ["all"] else list(dict.fromkeys(args.channel))
    unknown = [c for c in chosen if c not in info.names]
    if unknown:
        print(f"phaser-ros identify: {info.node} has no channel {', '.join(unknown)} (its "
              f"channels: {', '.join(info.names)})", file=sys.stderr)
        return 2
    print(f"identify: {info.node}: channels {', '.join(info.names)}; identifying "
          f"{', '.join(chosen)} in turn, the others at their safe_command", file=sys.stderr)
    designs: dict[str, Any] = {}
    rates: dict[str, float] = {}
    refused: list[str] = []
    for name in chosen:
        a = copy.copy(args)
        sim = info.drivers[name] == "sim"
        preset = args.preset or (info.presets[name] if sim and info.presets[name] in PRESETS
                                 else None)
        if a.command_limit is None and info.limits[name] > 0:
            a.command_limit = info.limits[name]
        rate = args.rate_hz or info.rate_hz or (PRESETS[preset].fs_hz if preset else None)
        rest = [info.safe[c] for c in info.names]
        json_path = (str(Path(args.out).with_suffix(f".{name}.identification.json"))
                     if args.out else (f"{Path(args.json).with_suffix('')}.{name}.json"
                                       if args.json else None))
        print(f"\n=== channel {name} ({preset or 'unknown'} preset, {info.drivers[name]} "
              "driver) ===", flush=True)
        try:
            plan = I._build_plan(a, preset, rate)
            I._check_amplitude_limit(a, preset, plan)
            played, record = I._run_on_ros(a, preset, plan, channel=info.names.index(name),
                                           channel_rest=rest, channel_name=name)
            try:
                ident = analyse(record, played)
            except IdentificationError as exc:
                raise I._Exit(1, f"refused: {exc}") from None
        except I._Exit as stop:
            print(f"phaser-ros identify: channel {name}: {stop}", file=sys.stderr)
            if stop.code != 1:
                return stop.code
            refused.append(name)
            continue
        except (IdentificationError, ValueError) as exc:
            print(f"phaser-ros identify: channel {name}: {exc}", file=sys.stderr)
            return 2
        checks = I._checks(a, ident, played, preset)
        plots = str(Path(args.plots) / name) if args.plots else None
        config = I._conclude(a, ident, checks, preset, json_path, plots)
        if config is None:
            refused.append(name)
        elif config is not True:
            designs[name] = config
            rates[name] = played.fs_hz
    if refused:
        print(f"phaser-ros identify: no parameter file written: channel(s) {', '.join(refused)} "
              "refused (the reasons above)", file=sys.stderr)
        return 1
    if args.out:
        if len(set(rates.values())) > 1:
            print(f"phaser-ros identify: no parameter file written: the channels were "
                  f"identified at different rates {rates} (one multi_controller rate_hz)",
                  file=sys.stderr)
            return 1
        doc = multi_controller_params(info.names, next(iter(rates.values())), designs, base)
        write_multi_controller_yaml(
            args.out, doc, header=f"# multi_controller parameters: phaser-ros identify "
                                  f"--channel {' '.join(chosen)} on {info.node}\n")
        print(f"wrote {args.out} (use: phaser-ros node multi_controller --ros-args "
              f"--params-file {args.out})")
    print(f"runtime {time.monotonic() - t_start:.1f} s")
    return 0
