"""phaser_ros.ros.wire against rclpy's own serialization (no DDS, well under a second).

Checked: the bytes CdrWriter writes equal ``rclpy.serialization.serialize_message``'s
for many random values (NaN, infinities, -0.0, range edges, empty / long / non-ASCII
strings) at every data byte -- the padding bytes, which Fast CDR leaves uninitialised,
are zeros in ours -- for the hot-path types and a few std_msgs ones; they round-trip
through ``deserialize_message``; CdrReader reads rclpy's bytes back to the same values
and records; values and types the message refuses are refused with a ValueError naming
the field, and bytes that are not the message with a ValueError.
"""

from __future__ import annotations

import math
import random
import re
import struct

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from std_msgs.msg import Bool, ColorRGBA, Float64, Header, Int8, String, UInt64  # noqa: E402

from msg_defs.msg import ControllerState, StampedScalar  # noqa: E402
from phaser_ros.ros.wire import _PRIMITIVES, CdrReader, CdrWriter, _leaves  # noqa: E402

TYPES = (StampedScalar, ControllerState, Float64, String, Header, Bool, Int8, UInt64, ColorRGBA)
SPECIAL = (math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, 1.7976931348623157e308, -1e-300)
TEXTS = ("", "piezo", "variable", "é", "日本語 ✓", "x" * 1000, "a\tb\n", "\U0001F600")


def _value(rng: random.Random, kind: str):
    if kind == "string":
        if rng.random() < 0.5:
            return rng.choice(TEXTS)
        return "".join(chr(rng.choice((rng.randint(1, 0x7F), rng.randint(0x80, 0xD7FF),
                                       rng.randint(0xE000, 0x10FFFF))))
                       for _ in range(rng.randint(0, 12)))
    if kind == "boolean":
        return rng.random() < 0.5
    if kind in ("double", "float"):
        x = rng.choice(SPECIAL) if rng.random() < 0.3 else rng.uniform(-1e6, 1e6)
        if kind == "float" and math.isfinite(x):
            x = struct.unpack("<f", struct.pack("<f", x if abs(x) < 3e38 else 1.5))[0]
        return x
    lo, hi = _PRIMITIVES[kind][2]
    return rng.choice((lo, hi, 0, rng.randint(lo, hi)))


def _message(msg_type, writer: CdrWriter, values):
    """The message with ``values``, set with rclpy's field checks on (``check_fields``:
    ``ROS_PYTHON_CHECK_FIELDS=1``; without them rclpy wraps an out-of-range int and cuts a
    string at a NUL silently)."""
    msg = msg_type(check_fields=True)
    for path, value in zip(writer.fields, values):
        *parents, last = path.split(".")
        obj = msg
        for part in parents:
            child = getattr(obj, part)
            if not child._check_fields:
                child = type(child)(check_fields=True)
                setattr(obj, part, child)
            obj = child
        setattr(obj, last, value)  # the message's own setter checks each value
    return msg


def _padding(fmt: str) -> set[int]:
    """Byte offsets of the 'x' pad bytes of a struct format."""
    pads, offset = set(), 0
    for count, char in re.findall(r"(\d*)([a-zA-Z?])", fmt):
        n = int(count or 1)
        if char == "x":
            pads.update(range(offset, offset + n))
        offset += n if char in "xs" else n * struct.calcsize("<" + char)
    return pads


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a)
                      and math.isnan(b))


@pytest.mark.parametrize("msg_type", TYPES, ids=lambda t: t.__name__)
def test_bytes_equal_rclpy_serialization_and_read_back(msg_type):
    rng = random.Random(12)
    writer, reader = CdrWriter(msg_type), CdrReader(msg_type)
    kinds = [kind for _path, kind in _leaves(msg_type)]
    strings = [i for i, k in enumerate(kinds) if k == "string"]
    for _ in range(150):
        values = tuple(_value(rng, k) for k in kinds)
        ours = writer.serialize(*values)
        expected = serialize_message(_message(msg_type, writer, values))
        bound = writer.bind(**{writer.fields[i]: values[i] for i in strings})
        assert ours == bound.pack(*(v for i, v in enumerate(values) if i not in strings))
        assert len(ours) == bound.size
        if strings:
            assert len(expected) == len(ours)
        else:  # serialize_message rounds a string-free message's buffer up to 4 bytes
            assert len(expected) - len(ours) in range(4) and len(expected) % 4 == 0
        pads = _padding(bound.format)
        assert all(ours[i] == 0 for i in pads)
        diff = [i for i in range(len(ours)) if i not in pads and ours[i] != expected[i]]
        assert not diff, (msg_type.__name__, values, diff, ours.hex(" "), expected.hex(" "))
        # round trip, and rclpy's bytes read back by ours
        back = deserialize_message(ours, msg_type)
        assert all(map(_same, CdrWriter(msg_type).values_of(back), values))
        for got in (reader.read(expected), reader.read(ours)):
            assert all(map(_same, got, values)), (got, values)
    rec = reader.record(ours)
    assert all(map(_same, writer.values_of(rec), values))


def test_hot_path_layout():
    w = CdrWriter(StampedScalar).bind(**{"header.frame_id": "piezo"})
    assert w.fields == ("header.stamp.sec", "header.stamp.nanosec", "value")
    assert w.format == "<4siI10sxxxxxxd"  # the double aligned to 8 after the 6-byte string
    data = w.pack(-1, 999_999_999, math.nan)  # negative seconds: an int32, as the message
    m = StampedScalar(value=math.nan)
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = -1, 999_999_999, "piezo"
    assert data[:22] == serialize_message(m)[:22] and data[28:] == serialize_message(m)[28:]
    state = CdrWriter(ControllerState).bind(**{"header.frame_id": "", "mode": "variable"})
    assert state.size == 144 and len(state.fields) == 17


@pytest.mark.parametrize("field,value", [("header.stamp.nanosec", -1),
                                         ("header.stamp.nanosec", 2**32),
                                         ("header.stamp.sec", 2**31),
                                         ("header.stamp.sec", -(2**31) - 1),
                                         ("header.stamp.sec", 1.0),
                                         ("value", "1.0"),
                                         ("value", 10**400)])
def test_values_the_message_refuses_are_refused(field, value):
    w = CdrWriter(StampedScalar).bind(**{"header.frame_id": ""})
    values = dict(zip(w.fields, (1, 2, 0.5)))
    values[field] = value
    with pytest.raises(ValueError, match=re.escape(f"StampedScalar.{field} = {value!r}")):
        w.pack(*values.values())
    with pytest.raises((AssertionError, TypeError, OverflowError)):  # rclpy's own refusal
        _message(StampedScalar, w, values.values())


def test_strings_and_counts_refused():
    w = CdrWriter(StampedScalar)
    with pytest.raises(ValueError, match="contains NUL"):
        w.serialize(1, 2, "a\x00b", 0.5)
    with pytest.raises(ValueError, match="a str is required"):
        w.serialize(1, 2, b"piezo", 0.5)
    with pytest.raises(ValueError):  # lone surrogate: not UTF-8
        w.serialize(1, 2, "\ud800", 0.5)
    with pytest.raises(ValueError, match="3 values for 4 fields"):
        w.serialize(1, 2, 0.5)
    with pytest.raises(TypeError, match="v_value"):  # Python's own arity check
        w.bind(**{"header.frame_id": ""}).pack(1, 2)
    with pytest.raises(ValueError, match="missing"):
        w.bind()


def test_types_it_cannot_encode_are_refused():
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovariance
    from std_msgs.msg import Byte, Float64MultiArray

    for msg_type, name in ((Float64MultiArray, "layout.dim"), (DiagnosticArray, "status"),
                           (PoseWithCovariance, "covariance"), (Byte, "data")):
        for cls in (CdrWriter, CdrReader):
            with pytest.raises(ValueError, match=f"{msg_type.__name__}.{name}"):
                cls(msg_type)
    with pytest.raises(ValueError, match="not a ROS message"):
        CdrWriter(float)


def test_reader_refuses_bytes_that_are_not_the_message_and_reads_big_endian():
    r = CdrReader(StampedScalar)
    good = CdrWriter(StampedScalar).serialize(5, 6, "ab", 1.25)
    for bad in (good[:-1], good[:10], b"", b"\x00\x07\x00\x00" + good[4:],  # XCDR2 kind
                good[:12] + b"\xff\xff\xff\x7f" + good[16:],  # string beyond the data
                good[:12] + b"\x00\x00\x00\x00" + good[16:]):  # length 0: no NUL
        with pytest.raises(ValueError):
            r.read(bad)
    big = b"\x00\x00\x00\x00" + struct.pack(">iII2sxxd", 5, 6, 3, b"ab", 1.25)
    assert r.read(big) == (5, 6, "ab", 1.25) == r.read(good)
    assert CdrReader(Float64).read(serialize_message(Float64(data=-2.5))) == (-2.5,)
