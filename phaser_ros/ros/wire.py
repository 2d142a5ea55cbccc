"""Fast CDR serialization of flat ROS messages for the 1 kHz publishes.

Why: ``Publisher.publish(msg)`` converts the Python message to its C struct
and serializes it (~20 us for ``msg_defs/StampedScalar``, ~30 us for
``msg_defs/ControllerState`` on the project's machine); ``publish(data)``
with ``data`` the message already serialized (``bytes``) sends it as is
(~5 us). :class:`CdrWriter` writes those bytes with one
:meth:`struct.Struct.pack` call whose format is derived once from the
message type's introspection (``SLOT_TYPES``), so the wire carries the same
message: the CDR that ``rclpy.serialization.serialize_message`` and the
typed publish write (XCDR1 plain CDR, little endian, as Fast DDS writes for
``rmw_fastrtps_cpp``).

Layout rules (OMG XCDR version 1, plain):

* a 4-byte encapsulation header ``00 01 00 00`` (``CDR_LE``, no options);
* each primitive aligned to its size (1, 2, 4 or 8 bytes) relative to the
  first byte after that header; padding bytes are written as zeros (Fast CDR
  leaves them as whatever was in its buffer: readers never look at them);
* a string: ``uint32`` length counting the terminating NUL, then the UTF-8
  bytes and the NUL;
* nested messages (``std_msgs/Header``, ``builtin_interfaces/Time``) inline,
  field by field, without alignment of their own;
* the data end without trailing padding, as the typed publish writes them
  (``serialize_message`` rounds the buffer of a message without strings up
  to a multiple of 4 bytes: its size estimate, not data).

Only flat messages are supported: primitives (``boolean``, ``float``,
``double``, ``int8`` ... ``uint64``), unbounded strings and nested messages
of those. Any other field (arrays, sequences, bounded strings, wide strings,
``char``, ``byte``/``octet``, ``long double``) is refused with a
``ValueError`` naming it when the writer is built.

Values: integers must be ``int`` within the field's range, floats anything
``float()`` accepts (NaN and infinities are sent as they are), booleans any
object (its truth value); a bad value raises ``ValueError`` naming the field
-- what the message's own setters refuse with their field checks on
(``ROS_PYTHON_CHECK_FIELDS=1``; off by default in Jazzy, and then the typed
publish silently wraps an out-of-range integer, e.g. ``nanosec`` 2**32 is sent
as 0). A string containing NUL is refused (the typed publish cuts it there).

>>> from std_msgs.msg import String
>>> CdrWriter(String).serialize("ab").hex(" ")
'00 01 00 00 03 00 00 00 61 62 00'
"""

from __future__ import annotations

import importlib
import struct
from collections import OrderedDict, namedtuple

__all__ = ["CdrWriter", "BoundWriter", "CdrReader", "ENCAPSULATION"]

#: encapsulation header of plain little-endian CDR (XCDR1 ``CDR_LE``, options 0)
ENCAPSULATION = b"\x00\x01\x00\x00"

#: rosidl basic type name -> (struct format character, size in bytes, int range or None)
_PRIMITIVES = {
    "boolean": ("?", 1, None),
    "float": ("f", 4, None),
    "double": ("d", 8, None),
    "int8": ("b", 1, (-(2**7), 2**7 - 1)),
    "uint8": ("B", 1, (0, 2**8 - 1)),
    "int16": ("h", 2, (-(2**15), 2**15 - 1)),
    "uint16": ("H", 2, (0, 2**16 - 1)),
    "int32": ("i", 4, (-(2**31), 2**31 - 1)),
    "uint32": ("I", 4, (0, 2**32 - 1)),
    "int64": ("q", 8, (-(2**63), 2**63 - 1)),
    "uint64": ("Q", 8, (0, 2**64 - 1)),
}

_STRING = "string"
_MAX_CACHED = 64  # distinct string combinations kept by CdrWriter.serialize


def _nested_class(slot_type):
    """The Python message class of a rosidl ``NamespacedType``."""
    module = importlib.import_module(".".join(slot_type.namespaces))
    return getattr(module, slot_type.name)


def _leaves(msg_type, prefix: str = "", root: str = "") -> list[tuple[str, str]]:
    """``(path, kind)`` of every primitive/string field of ``msg_type``, in CDR order.

    ``kind`` is a key of :data:`_PRIMITIVES` or ``"string"``.

    Raises
    ------
    ValueError
        A field that is not a supported primitive, an unbounded string or a
        nested message of those (named by its path from the outer type).
    """
    try:
        names = list(msg_type.get_fields_and_field_types())
        types = list(msg_type.get_fields_and_field_types().values())
        slots = msg_type.SLOT_TYPES
    except AttributeError:
        raise ValueError(f"{msg_type!r} is not a ROS message class (no introspection)") from None
    root = root or msg_type.__name__
    out = []
    for name, idl, slot in zip(names, types, slots):
        path = prefix + name
        kind = type(slot).__name__
        if kind == "BasicType" and slot.typename in _PRIMITIVES:
            out.append((path, slot.typename))
        elif kind == "UnboundedString":
            out.append((path, _STRING))
        elif kind == "NamespacedType":
            out.extend(_leaves(_nested_class(slot), path + ".", root))
        else:
            raise ValueError(
                f"{root}.{path} ({idl}): CdrWriter/CdrReader handle flat messages only "
                "(booleans, float32/64, int8-uint64, unbounded strings, nested messages of "
                "those), not arrays, sequences, bounded or wide strings, byte, char or long "
                "double")
    return out


def _encode_string(path: str, text) -> bytes:
    """The CDR of one string: uint32 length (incl. the NUL), UTF-8 bytes, NUL."""
    if not isinstance(text, str):
        raise ValueError(f"{path} = {text!r}: a str is required")
    data = text.encode("utf-8")  # UnicodeEncodeError (a ValueError) for lone surrogates
    if b"\x00" in data:
        raise ValueError(f"{path} = {text!r}: contains NUL (rclpy would cut the string there)")
    return struct.pack("<I", len(data) + 1) + data + b"\x00"


class BoundWriter:
    """Serializer of one message type with its string fields fixed.

    Built by :meth:`CdrWriter.bind`. ``pack(*values)`` takes the values of
    the non-string fields in order (:attr:`fields`) and returns the
    serialized message (``bytes``, for ``Publisher.publish``); the format
    and the strings' bytes are computed once, here.

    Attributes
    ----------
    fields : tuple of str
        Dotted paths of the values ``pack`` takes, in order.
    strings : dict
        The fixed string fields, path -> value.
    size : int
        Length of every message it writes, bytes (encapsulation included).
    """

    def __init__(self, leaves: list[tuple[str, str]], strings: dict[str, str], type_name: str):
        fmt = ["<4s"]
        args = ["_encap"]
        consts = {"_encap": ENCAPSULATION}
        params = []
        self._checks = []  # (path, kind) of each value, for error messages
        offset = 0  # relative to the first byte after the encapsulation header
        for path, kind in leaves:
            if kind == _STRING:
                piece = _encode_string(path, strings[path])
                pad = -offset % 4
                name = f"_s{len(consts)}"
                consts[name] = piece
                fmt.append("x" * pad + f"{len(piece)}s")
                args.append(name)
                offset += pad + len(piece)
                continue
            char, size, _ = _PRIMITIVES[kind]
            pad = -offset % size
            fmt.append("x" * pad + char)
            name = "v_" + path.replace(".", "_")
            params.append(name)
            args.append(name)
            self._checks.append((path, kind))
            offset += pad + size
        self.fields = tuple(path for path, _ in self._checks)
        self.strings = dict(strings)
        self.type_name = type_name
        self.format = "".join(fmt)
        self._struct = struct.Struct(self.format)
        self.size = self._struct.size
        # one generated function: a Python call and one Struct.pack, the strings inserted as
        # constants (a generic argument splice costs more than the pack itself)
        src = (f"def pack({', '.join(params)}):\n"
               f"    try:\n"
               f"        return _pack({', '.join(args)})\n"
               f"    except (_error, OverflowError, TypeError):\n"
               f"        raise _explain(({', '.join(params)}{',' if params else ''})) from None\n")
        namespace = dict(consts, _pack=self._struct.pack, _error=struct.error,
                         _explain=self._explain)
        exec(compile(src, f"<CdrWriter {type_name}>", "exec"), namespace)  # noqa: S102
        self.pack = namespace["pack"]

    def _explain(self, values: tuple) -> ValueError:
        """The ValueError naming the first value ``pack`` cannot write."""
        if len(values) != len(self._checks):
            return ValueError(f"{self.type_name}: {len(values)} values for "
                              f"{len(self._checks)} fields {self.fields}")
        for (path, kind), value in zip(self._checks, values):
            char, _, limits = _PRIMITIVES[kind]
            if limits is not None:
                if type(value) is bool or not isinstance(value, int):
                    return ValueError(f"{self.type_name}.{path} = {value!r}: an int is "
                                      f"required ({kind})")
                if not limits[0] <= value <= limits[1]:
                    return ValueError(f"{self.type_name}.{path} = {value!r}: outside the "
                                      f"{kind} range [{limits[0]}, {limits[1]}]")
            try:
                struct.pack("<" + char, value)
            except (struct.error, OverflowError, TypeError) as exc:
                return ValueError(f"{self.type_name}.{path} = {value!r} ({kind}): {exc}")
        return ValueError(f"{self.type_name}: values {values!r} cannot be packed")


class CdrWriter:
    """CDR serializer of one flat message type (see the module docstring).

    Parameters
    ----------
    msg_type : type
        A ROS message class (``msg_defs.msg.StampedScalar``, ...).

    Attributes
    ----------
    fields : tuple of str
        Dotted paths of every field written, in CDR order (nested messages
        flattened: ``header.stamp.sec``, ``header.stamp.nanosec``,
        ``header.frame_id``, ...).
    string_fields : tuple of str
        The string fields among them.

    Raises
    ------
    ValueError
        ``msg_type`` has a field the writer cannot encode (named).

    Examples
    --------
    >>> from msg_defs.msg import StampedScalar
    >>> w = CdrWriter(StampedScalar).bind(**{"header.frame_id": ""})
    >>> w.fields
    ('header.stamp.sec', 'header.stamp.nanosec', 'value')
    >>> len(w.pack(1, 2, 0.5))
    28
    """

    def __init__(self, msg_type) -> None:
        self.msg_type = msg_type
        self._leaves = _leaves(msg_type)
        self.fields = tuple(path for path, _ in self._leaves)
        self.string_fields = tuple(path for path, kind in self._leaves if kind == _STRING)
        self._string_index = tuple(i for i, (_, kind) in enumerate(self._leaves)
                                   if kind == _STRING)
        self._bound: OrderedDict[tuple, BoundWriter] = OrderedDict()

    def bind(self, **strings: str) -> BoundWriter:
        """A :class:`BoundWriter` with the string fields fixed (dotted paths as keywords,
        ``**{"header.frame_id": "piezo"}``).

        Raises
        ------
        ValueError
            A string field missing or unknown, or a string that cannot be
            written (not a ``str``, contains NUL, not encodable as UTF-8).
        """
        missing = set(self.string_fields) - set(strings)
        unknown = set(strings) - set(self.string_fields)
        if missing or unknown:
            raise ValueError(f"{self.msg_type.__name__}: string fields {self.string_fields} "
                             f"must all be given (missing {sorted(missing)}, unknown "
                             f"{sorted(unknown)})")
        return BoundWriter(self._leaves, strings, self.msg_type.__name__)

    def serialize(self, *values) -> bytes:
        """The serialized message for ``values``, one per :attr:`fields` (strings as ``str``).

        Slower than a :class:`BoundWriter` (the strings are looked up per
        call; the last 64 combinations are kept).

        Raises
        ------
        ValueError
            Wrong number of values, or a value the field cannot hold (named).
        """
        if len(values) != len(self.fields):
            raise ValueError(f"{self.msg_type.__name__}: {len(values)} values for "
                             f"{len(self.fields)} fields {self.fields}")
        key = tuple(values[i] for i in self._string_index)
        bound = self._bound.get(key)
        if bound is None:
            bound = self.bind(**dict(zip(self.string_fields, key)))
            self._bound[key] = bound
            if len(self._bound) > _MAX_CACHED:
                self._bound.popitem(last=False)
        else:
            self._bound.move_to_end(key)
        return bound.pack(*(v for i, v in enumerate(values) if i not in self._string_index))

    def values_of(self, msg) -> tuple:
        """The values of ``msg`` (an instance of the type) in :attr:`fields` order."""
        out = []
        for path in self.fields:
            obj = msg
            for part in path.split("."):
                obj = getattr(obj, part)
            out.append(obj)
        return tuple(out)


def _advance(offset: int, leaves) -> tuple[int, list[str]]:
    """Offset after the fixed-size ``leaves`` starting at ``offset``, and their formats."""
    fmt = []
    for _path, kind in leaves:
        char, size, _ = _PRIMITIVES[kind]
        pad = -offset % size
        fmt.append("x" * pad + char)
        offset += pad + size
    return offset, fmt


class CdrReader:
    """Decoder of one flat message type from its CDR bytes (the inverse of :class:`CdrWriter`).

    ``read(data)`` returns the values of every field in :attr:`fields`
    order (strings decoded); ``record(data)`` returns them as a read-only
    record with the message's attribute structure (``rec.header.stamp.sec``,
    ``rec.value``; nested records are named tuples), so code written for the
    message class reads it unchanged -- at a fraction of the cost of the
    typed take, whose message classes run Python ``__init__`` and setter
    checks per field. Plain CDR in either byte order is read; anything else
    (another encapsulation, too short, a bad string) raises ``ValueError``.

    Parameters
    ----------
    msg_type : type
        A ROS message class.

    Raises
    ------
    ValueError
        ``msg_type`` has a field the reader cannot decode (named).

    Examples
    --------
    >>> from msg_defs.msg import StampedScalar
    >>> data = CdrWriter(StampedScalar).serialize(3, 4, "piezo", 0.25)
    >>> CdrReader(StampedScalar).read(data)
    (3, 4, 'piezo', 0.25)
    >>> rec = CdrReader(StampedScalar).record(data)
    >>> rec.header.stamp.nanosec, rec.header.frame_id, rec.value
    (4, 'piezo', 0.25)
    """

    def __init__(self, msg_type) -> None:
        self.msg_type = msg_type
        leaves = _leaves(msg_type)
        self.fields = tuple(path for path, _ in leaves)
        # segments: the fixed-size leaves before each string, then those after the last
        self._segments: list[list[tuple[str, str]]] = [[]]
        for path, kind in leaves:
            if kind == _STRING:
                self._segments.append([])
            else:
                self._segments[-1].append((path, kind))
        self._n_strings = len(self._segments) - 1
        self._string_at = tuple(i for i, (_, kind) in enumerate(leaves) if kind == _STRING)
        self._plans: dict[tuple, tuple] = {}  # (byte order, string lengths) -> (Struct, end)
        self._make_record = _record_factory(msg_type, self.fields)
        # the common case, little endian with at most one string: one generated function
        # (a length read, a dict lookup, one unpack_from), the general walk otherwise
        self._fast: dict[int, object] = {}  # first string's length -> Struct.unpack_from
        first = self._first_at = self._plan("<", ())[1] if self._n_strings else None
        src = ["def read(data):",
               "    if data[:2] != b'\\x00\\x01':",
               "        return _slow(data)"]
        if self._n_strings == 0:
            src.append("    try:\n        return _unpack(data)\n    except _error:\n"
                       "        return _slow(data)")
        elif self._n_strings == 1:
            i = self._string_at[0]
            src += ["    try:",
                    f"        unpack = _fast.get(_u32(data, {4 + first})[0])",
                    "        if unpack is None:",
                    "            return _slow(data)",
                    "        v = unpack(data)",
                    "    except _error:",
                    "        return _slow(data)",
                    f"    return v[:{i}] + (v[{i}].decode(),) + v[{i + 1}:]"]
        else:
            src.append("    return _slow(data)")
        namespace = {"_slow": self._read_slow, "_fast": self._fast, "_error": struct.error,
                     "_u32": struct.Struct("<I").unpack_from}
        if self._n_strings == 0:
            namespace["_unpack"] = self._plan("<", ())[0].unpack_from
        exec(compile("\n".join(src) + "\n", f"<CdrReader {msg_type.__name__}>", "exec"),
             namespace)  # noqa: S102
        self.read = namespace["read"]

    def _plan(self, order: str, lengths: tuple[int, ...]):
        """(Struct over the whole payload, next string's offset or None) for these lengths."""
        offset, fmt = 0, [order + "4x"]
        for i, length in enumerate(lengths):
            offset, seg = _advance(offset, self._segments[i])
            pad = -offset % 4
            fmt += seg + ["x" * pad + "4x" + f"{length - 1}sx"]
            offset += pad + 4 + length
        if len(lengths) < self._n_strings:  # the next string's length field, to read first
            offset, _ = _advance(offset, self._segments[len(lengths)])
            return None, offset + (-offset % 4)
        _, seg = _advance(offset, self._segments[-1])
        plan = struct.Struct("".join(fmt + seg)), None
        return plan

    def read(self, data: bytes) -> tuple:  # replaced per instance by the generated fast path
        """The values of every field of the serialized message ``data``, in :attr:`fields` order.

        Raises
        ------
        ValueError
            ``data`` is not a plain-CDR ``msg_type`` (named why).
        """
        head = data[:2]
        if head == b"\x00\x01":
            order = "<"
        elif head == b"\x00\x00":
            order = ">"
        else:
            raise ValueError(f"{self.msg_type.__name__}: encapsulation {bytes(data[:4]).hex()} "
                             "is not plain CDR (00 00 / 00 01)")
        lengths: tuple[int, ...] = ()
        try:
            while True:
                key = (order, lengths)
                plan = self._plans.get(key)
                if plan is None:
                    plan = self._plans[key] = self._plan(order, lengths)
                    if len(self._plans) > 4 * _MAX_CACHED:
                        self._plans.clear()
                        self._plans[key] = plan
                unpack, next_at = plan
                if unpack is not None:
                    values = unpack.unpack_from(data)
                    break
                (length,) = struct.unpack_from(order + "I", data, 4 + next_at)
                if length < 1:
                    raise ValueError(f"{self.msg_type.__name__}: string length 0 (no NUL)")
                lengths += (length,)
        except struct.error as exc:
            raise ValueError(f"{self.msg_type.__name__}: {len(data)} bytes do not hold the "
                             f"message ({exc})") from None
        if self._n_strings:
            values = list(values)
            for i in self._string_at:
                values[i] = values[i].decode("utf-8")  # UnicodeDecodeError is a ValueError
            values = tuple(values)
        return values

    def record(self, data: bytes):
        """:meth:`read` as a record with the message's attribute structure (see the class)."""
        return self._make_record(self.read(data))

    def _read_slow(self, data: bytes) -> tuple:
        """:meth:`read` by the general walk; teaches the fast path a new string length."""
        values = CdrReader.read(self, data)
        if self._n_strings == 1 and data[:2] == b"\x00\x01" and len(self._fast) < 4 * _MAX_CACHED:
            (length,) = struct.unpack_from("<I", data, 4 + self._first_at)
            self._fast[length] = self._plans[("<", (length,))][0].unpack_from
        return values


def _record_factory(msg_type, fields: tuple[str, ...]):
    """A function: flat values (``fields`` order) -> nested named tuples shaped like ``msg_type``."""
    classes: dict[str, type] = {}
    counter = [0]

    def build(cls, prefix: str) -> str:
        names = list(cls.get_fields_and_field_types())
        slots = cls.SLOT_TYPES
        rec = namedtuple(cls.__name__, names)  # attribute access like the message's
        key = f"_C{len(classes)}"
        classes[key] = rec
        parts = []
        for name, slot in zip(names, slots):
            if type(slot).__name__ == "NamespacedType":
                parts.append(build(_nested_class(slot), prefix + name + "."))
            else:
                parts.append(f"v[{counter[0]}]")
                counter[0] += 1
        return f"_new({key}, ({', '.join(parts)}{',' if len(parts) == 1 else ''}))"

    expr = build(msg_type, "")
    assert counter[0] == len(fields)
    namespace = dict(classes, _new=tuple.__new__)
    exec(compile(f"def make(v):\n    return {expr}\n", f"<CdrReader {msg_type.__name__}>",
                 "exec"), namespace)  # noqa: S102
    return namespace["make"]
