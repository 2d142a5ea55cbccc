"""Channels of a multi-channel node: the ``channels`` list, per-channel parameters, the wire.

The multi-channel nodes (:mod:`phaser_ros.nodes.multi_actuator`,
:mod:`phaser_ros.nodes.multi_controller`) follow ros2_control's convention
for a list of joints: a read-only string-array parameter ``channels`` names
the channels (their order is the order of the values in every
``msg_defs/ChannelValues`` message), and each per-channel parameter is
declared once per channel as ``<channel>.<name>`` -- in a parameter file the
channel is a nested mapping::

    multi_controller:
      ros__parameters:
        channels: [x, y, z]
        x:
          mode: variable
          loop_gain: 20.2

``ChannelValues`` is not a flat message (``float64[]``), so
:class:`phaser_ros.ros.wire.CdrWriter` / ``CdrReader`` do not cover it: the
1 kHz path packs and reads its CDR bytes here (:func:`pack_channel_values`,
:func:`read_channel_values`; the tests check them against rclpy's own
serialization), at a fraction of the typed publish's and take's cost.
"""

from __future__ import annotations

import dataclasses
import re
import struct
from array import array
from typing import Any, Sequence

from phaser_ros.ros.params import ParamSpec, declare_parameters

__all__ = ["CHANNELS", "MAX_CHANNELS", "check_channel_names", "declare_channels",
           "channel_specs", "channel_values", "split_channel_name", "pack_channel_values",
           "read_channel_values"]

#: most channels a node accepts (a deformable mirror's few hundred actuators fit)
MAX_CHANNELS = 1024

_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")

#: the channel list parameter (ros2_control's ``joints``)
CHANNELS = ParamSpec("channels", ["x"],
                     "names of the channels, in the order of the values of every "
                     "ChannelValues message (each a ROS name token: a letter, then letters, "
                     "digits, '_'); each channel's parameters are <channel>.<name>",
                     read_only=True, min_length=1)


def check_channel_names(names: Sequence[str]) -> list[str]:
    """The channel names, validated.

    Raises
    ------
    ValueError
        An empty list, more than :data:`MAX_CHANNELS`, a name that is not a
        ROS name token (a letter, then letters, digits, underscores) or a
        duplicate; the message names it.
    """
    names = [str(n) for n in names]
    if not names:
        raise ValueError("channels must name at least one channel")
    if len(names) > MAX_CHANNELS:
        raise ValueError(f"channels lists {len(names)} channels, at most {MAX_CHANNELS}")
    for n in names:
        if not _NAME.match(n):
            raise ValueError(f"channel name {n!r} is not a ROS name token (a letter, then "
                             "letters, digits, '_')")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"channel name(s) {dup} listed more than once")
    return names


def declare_channels(node) -> list[str]:
    """Declare ``channels`` on ``node`` and return the validated names (``ValueError``)."""
    from rclpy.parameter import Parameter

    spec = dataclasses.replace(CHANNELS, type=Parameter.Type.STRING_ARRAY)
    return check_channel_names(declare_parameters(node, [spec])["channels"])


def channel_specs(channels: Sequence[str], specs: Sequence[ParamSpec],
                  defaults: dict[str, dict[str, Any]] | None = None) -> tuple[ParamSpec, ...]:
    """``specs`` declared once per channel as ``<channel>.<name>`` (same type, range, rules).

    ``defaults``: per-channel default overrides, ``{channel: {name: value}}``.
    """
    out = []
    for ch in channels:
        over = (defaults or {}).get(ch, {})
        for s in specs:
            out.append(dataclasses.replace(s, name=f"{ch}.{s.name}",
                                           default=over.get(s.name, s.default)))
    return tuple(out)


def split_channel_name(name: str) -> tuple[str, str] | None:
    """``'x.loop_gain'`` -> ``('x', 'loop_gain')``; None for a node-level name."""
    ch, dot, rest = name.partition(".")
    return (ch, rest) if dot and rest else None


def channel_values(values: dict[str, Any], channel: str, names: Sequence[str]) -> dict[str, Any]:
    """The parameters ``names`` of ``channel`` from the node's values, without the prefix."""
    return {n: values[f"{channel}.{n}"] for n in names}


# ----------------------------------------------------------------- the wire
_ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR little endian
_HEAD = struct.Struct("<iII")  # stamp sec, nanosec, frame_id length (with its NUL)


def pack_channel_values(sec: int, nanosec: int, values) -> bytes:
    """The CDR bytes of a ``ChannelValues`` with an empty ``frame_id`` (publishable as is).

    Parameters
    ----------
    sec, nanosec : int
        ``header.stamp``.
    values : sequence of float
        One per channel (at least one).
    """
    n = len(values)
    # frame_id '' = length 1 + NUL, padded to 4; the sequence length; 4 bytes of padding so
    # the doubles start at an offset that is a multiple of 8 (CDR alignment)
    return b"".join((_ENCAPSULATION, _HEAD.pack(sec, nanosec, 1), b"\x00\x00\x00\x00",
                     struct.pack("<I", n), b"\x00\x00\x00\x00",
                     array("d", values).tobytes()))


def read_channel_values(data: bytes) -> tuple[int, int, array]:
    """``(stamp sec, stamp nanosec, values)`` from the CDR bytes of a ``ChannelValues``.

    Raises
    ------
    ValueError
        Bytes that are not a little-endian CDR ``ChannelValues`` (too short,
        a length beyond the data).
    """
    mv = memoryview(data)
    if len(mv) < 20 or bytes(mv[:4]) != _ENCAPSULATION:
        raise ValueError(f"not a little-endian CDR message ({len(mv)} bytes)")
    sec, nsec, slen = _HEAD.unpack_from(mv, 4)
    off = 12 + slen  # payload offset (after the encapsulation) past the frame_id
    off = (off + 3) & ~3
    if off + 4 > len(mv) - 4:
        raise ValueError(f"ChannelValues: frame_id length {slen} beyond the {len(mv)} bytes")
    (n,) = struct.unpack_from("<I", mv, 4 + off)
    off += 4
    if n:
        off = (off + 7) & ~7
    end = 4 + off + 8 * n
    if end > len(mv):
        raise ValueError(f"ChannelValues: {n} values beyond the {len(mv)} bytes")
    values = array("d")
    values.frombytes(mv[4 + off:end])
    return sec, nsec, values
