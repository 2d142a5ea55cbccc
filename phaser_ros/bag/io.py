"""Read and write rosbag2 bags without ROS (rosbags + zstandard).

Reading (:class:`BagReader`, :func:`open_bag`) accepts what ``ros2 bag
record`` writes:

* a bag directory with ``metadata.yaml`` (any version 1..9), sqlite3 or MCAP
  storage, split into several files or not, compressed per file or per
  message (zstd) or in MCAP chunks (zstd, lz4);
* a single ``.mcap`` or ``.db3`` file without ``metadata.yaml`` (also
  ``.mcap.zstd`` / ``.db3.zstd``), and a directory without ``metadata.yaml``
  holding such files (read in name order, with a note).

Nothing is ever written into the bag being read: sqlite3 files are opened
read-only and immutable, MCAP files read-only, compressed files are
decompressed into a temporary directory elsewhere.

Messages are decoded with the ROS 2 Jazzy type definitions plus the
project's ``msg_defs`` (from their installed ``.msg`` files), and for any
other type with the definitions stored in the bag.  Built-in definitions win
over stored ones (``ros2 bag record`` sometimes stores bogus ones), except
when the bag's type hash proves the stored definition is the one the data was
written with.  A topic whose type cannot be decoded is listed with a note;
it is never fatal unless it is the topic asked for.

Writing (:class:`BagWriter`) produces version-9 bags as Jazzy's rosbag2 does:
``metadata.yaml`` with the offered QoS profiles as a YAML sequence (Jazzy's
enum names), the RIHS01 type description hash per topic, the message
definitions (``ros2msg``) in the storage, and for MCAP the channel metadata
keys ``offered_qos_profiles`` and ``topic_type_hash``.

Every failure is raised as :class:`BagError`, one line naming the file and
the problem; the command-line tools print it and exit with status 2.
"""

from __future__ import annotations

import heapq
import io as _io
import math
import operator
import re
import os
import sys
import tempfile
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Optional, Sequence

__all__ = [
    "BagError",
    "TopicInfo",
    "FieldSpec",
    "BagReader",
    "BagWriter",
    "open_bag",
    "make_typestore",
    "find_msg_file",
    "parse_spec",
    "absolute_topic",
    "resolve_field",
    "numeric_fields",
    "NUMERIC_TYPES",
    "FLOAT_TYPES",
    "STORAGES",
    "COMPRESSION_MODES",
    "METADATA_VERSION",
    "jazzy_metadata_yaml",
    "convert_bag",
]

#: rosbag2 metadata version written (Jazzy's).
METADATA_VERSION = 9
#: storage identifiers (as in ``ros2 bag record --storage``).
STORAGES = ("mcap", "sqlite3")
#: ``ros2 bag record --compression-mode`` values.
COMPRESSION_MODES = ("none", "file", "message")
#: ROS primitive types read as numbers.
NUMERIC_TYPES = frozenset(
    ("float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
     "int64", "uint64"))
#: floating-point primitives: what counts as a usable signal when searching a bag.
FLOAT_TYPES = frozenset(("float32", "float64"))
#: nested types that are time stamps, not signals.
_TIME_TYPES = frozenset(("builtin_interfaces/msg/Time", "builtin_interfaces/msg/Duration"))

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_SQLITE_MAGIC = b"SQLite format 3\x00"
_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"
_SEP = "=" * 80 + "\n"


class BagError(Exception):
    """A bag cannot be read or written; the message is one line naming the problem."""


# --------------------------------------------------------------------------
# type definitions


def _share_dirs() -> list[Path]:
    """``<prefix>/share`` directories where ROS packages install their interfaces."""
    out: list[Path] = []
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            out.append(Path(prefix) / "share")
    out.append(Path(sys.prefix) / "share")
    repo = Path(__file__).resolve().parents[2]
    out.append(repo)  # source checkout: <repo>/msg_defs/msg/*.msg
    seen: list[Path] = []
    for p in out:
        if p not in seen:
            seen.append(p)
    return seen


def find_msg_file(msgtype: str) -> Optional[Path]:
    """Return the installed ``.msg`` file of ``pkg/msg/Name``, or None.

    Looks in ``<prefix>/share/<pkg>/msg/<Name>.msg`` for every prefix of
    ``AMENT_PREFIX_PATH``, then the running Python's prefix, then the source
    tree of this repository (``msg_defs/msg``).
    """
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        return None
    pkg, _, name = parts
    for share in _share_dirs():
        candidate = share / pkg / "msg" / f"{name}.msg"
        if candidate.is_file():
            return candidate
    return None


def _msg_defs_types() -> dict:
    from rosbags.typesys import get_types_from_msg

    types: dict = {}
    for name in ("StampedScalar", "ControllerState", "HysteresisMetrics", "ChannelValues"):
        path = find_msg_file(f"msg_defs/msg/{name}")
        if path is not None:
            types.update(get_types_from_msg(path.read_text(), f"msg_defs/msg/{name}"))
    return types


def make_typestore():
    """Return a rosbags typestore with ROS 2 Jazzy's types and the project's ``msg_defs``.

    Returns
    -------
    rosbags.typesys.store.Typestore
        A fresh store (callers may register more types in it).
    """
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(_msg_defs_types())
    return store


def register_installed(store, msgtype: str) -> bool:
    """Register ``msgtype`` (and its unknown dependencies) from installed ``.msg`` files.

    Returns True when the type is (now) known to ``store``.
    """
    from rosbags.typesys import get_types_from_msg

    pending = [msgtype]
    added: dict = {}
    while pending:
        name = pending.pop()
        if name in store.fielddefs or name in added:
            continue
        path = find_msg_file(name)
        if path is None:
            return False
        try:
            types = get_types_from_msg(path.read_text(), name)
        except Exception:  # noqa: BLE001 - an unparsable file means: unknown type
            return False
        added.update(types)
        for _, fields in types.values():
            for _, desc in fields:
                for ref in _refs(desc):
                    if ref not in store.fielddefs and ref not in added:
                        pending.append(ref)
    try:
        store.register(added)
    except Exception:  # noqa: BLE001
        return False
    return _resolvable(store, msgtype)


def _refs(desc) -> Iterator[str]:
    from rosbags.typesys.base import Nodetype

    kind, detail = desc
    if kind == Nodetype.NAME:
        yield detail
    elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        yield from _refs(detail[0])


def _resolvable(store, msgtype: str) -> bool:
    try:
        store.get_msgdef(msgtype)
    except Exception:  # noqa: BLE001
        return False
    return True


def _renamed(types: dict, names: dict[str, str]) -> dict:
    """``types`` with the type names in ``names`` (keys and references) replaced."""
    from rosbags.typesys.base import Nodetype

    def fix(desc):
        kind, detail = desc
        if kind == Nodetype.NAME:
            return kind, names.get(detail, detail)
        if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            return kind, (fix(detail[0]), detail[1])
        return desc

    return {names.get(k, k): (consts, [(n, fix(d)) for n, d in fields])
            for k, (consts, fields) in types.items()}


#: rosidl's service event message (rosidl_generator_type_description / service_msgs, Jazzy)
_EVENT_MSG = ("service_msgs/msg/ServiceEventInfo info\n"
              "{base}_Request[<=1] request\n{base}_Response[<=1] response\n")


def _stored_service_types(msgtype: str, data: str) -> dict:
    """Types of a service's request, response and event from a stored ``.srv`` text.

    rosbag2 stores the service definition (``request --- response``, then
    ``MSG:`` blocks of the types they use) for a ``pkg/srv/Name_Event``
    topic (``*/_service_event``).  The event is rosidl's:
    ``service_msgs/ServiceEventInfo info``, ``Name_Request[<=1] request``,
    ``Name_Response[<=1] response``.  rosbags parses ``msg`` text only, so
    the parts are parsed under ``pkg/msg/...`` names and renamed.
    """
    from rosbags.typesys import get_types_from_msg

    pkg, _, name = msgtype.split("/")
    service = name.rsplit("_", 1)[0]
    main, *deps = data.split(_SEP)
    request, sep, response = main.partition("\n---\n")
    if not sep:
        if main.strip().startswith("---"):
            request, response = "", main.strip()[3:]
        else:
            raise ValueError(f"stored definition of {msgtype} is not a service (no '---')")
    tmp = f"{pkg}/msg/{service}"
    real = f"{pkg}/srv/{service}"
    types: dict = {}
    for part in deps:  # "MSG: pkg/msg/Type\n<definition>"
        head, _, body = part.partition("\n")
        if head.startswith("MSG: "):
            types.update(get_types_from_msg(body, head[5:].strip()))
    types.update(get_types_from_msg(request, f"{tmp}_Request"))
    types.update(get_types_from_msg(response, f"{tmp}_Response"))
    types.update(get_types_from_msg(_EVENT_MSG.format(base=tmp), f"{tmp}_Event"))
    return _renamed(types, {f"{tmp}_{k}": f"{real}_{k}" for k in ("Request", "Response", "Event")})


def _stored_types(msgtype: str, msgdef) -> dict:
    """Types described by a bag's stored message definition (``ros2msg`` or IDL).

    A service type (``pkg/srv/Name_Event``, ``_Request``, ``_Response``) is
    read from the stored ``.srv`` text (:func:`_stored_service_types`).
    """
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    fmt, data = msgdef.format, msgdef.data
    if not data.strip():
        return {}
    parts = msgtype.split("/")
    if (fmt == MessageDefinitionFormat.MSG and len(parts) == 3 and parts[1] == "srv"
            and parts[2].rsplit("_", 1)[-1] in ("Event", "Request", "Response")):
        return _stored_service_types(msgtype, data)
    if fmt == MessageDefinitionFormat.MSG:
        return get_types_from_msg(data, msgtype)
    if fmt == MessageDefinitionFormat.IDL:
        types: dict = {}
        if data.startswith(_SEP + "IDL: "):
            for part in data.split(_SEP)[1:]:
                _, idl = part.split("\n", 1)
                types.update(get_types_from_idl(idl))
        else:
            types.update(get_types_from_idl(data))
        return types
    return {}


# --------------------------------------------------------------------------
# field specs


@dataclass(frozen=True)
class FieldSpec:
    """A numeric scalar field of a topic: ``TOPIC.a.b``.

    Attributes
    ----------
    topic : str
        Absolute topic name.
    field : str
        Dotted field path inside the message ('' for the whole message).
    """

    topic: str
    field: str = ""

    def __str__(self) -> str:
        return f"{self.topic}.{self.field}" if self.field else self.topic


def absolute_topic(name: str) -> str:
    """``name`` with a leading ``/`` (bags and the graph name topics absolutely)."""
    return name if name.startswith("/") else "/" + name


def parse_spec(spec: str) -> FieldSpec:
    """Parse ``TOPIC[.field[.sub]]`` (topic names contain no dots).

    A relative topic (``controller_state``) is taken in the root namespace
    (``/controller_state``), as a bag records absolute names.

    Raises
    ------
    BagError
        Empty topic or field, or whitespace in the spec.
    """
    text = str(spec).strip()
    if not text or any(c.isspace() for c in text):
        raise BagError(f"bad topic spec {spec!r}: expected TOPIC or TOPIC.field")
    topic, _, fld = text.partition(".")
    if not topic or topic == "/" or (_ and not fld) or ".." in text or text.endswith("."):
        raise BagError(f"bad topic spec {spec!r}: expected TOPIC or TOPIC.field")
    topic = absolute_topic(topic)
    return FieldSpec(topic.rstrip("/") or topic, fld)


def _walk_fields(store, msgtype: str, prefix: str, depth: int,
                 out: list, floats_only: bool) -> None:
    from rosbags.typesys.base import Nodetype

    if depth > 4 or msgtype not in store.fielddefs:
        return
    _, fields = store.fielddefs[msgtype]
    for name, (kind, detail) in fields:
        path = f"{prefix}{name}"
        if kind == Nodetype.BASE:
            typ = detail[0]
            if typ in (FLOAT_TYPES if floats_only else NUMERIC_TYPES):
                out.append((path, typ))
        elif kind == Nodetype.NAME and detail not in _TIME_TYPES and detail != "std_msgs/msg/Header":
            _walk_fields(store, detail, path + ".", depth + 1, out, floats_only)
        elif _optional_message(kind, detail):
            _walk_fields(store, detail[0][1], path + ".", depth + 1, out, floats_only)


def _optional_message(kind, detail) -> bool:
    """True for a bounded sequence of at most one message (``T[<=1]``).

    That is how rosidl makes a field optional: a service event's
    ``request`` and ``response``.  Its fields are read as ``name.field``
    (NaN when the sequence is empty, so the sample is skipped).
    """
    from rosbags.typesys.base import Nodetype

    return kind == Nodetype.SEQUENCE and detail[1] == 1 and detail[0][0] == Nodetype.NAME


def numeric_fields(store, msgtype: str, floats_only: bool = False) -> list[tuple[str, str]]:
    """List the numeric scalar fields of ``msgtype`` as ``(dotted_path, primitive)``.

    Headers, time stamps and durations are skipped (they are not signals);
    arrays and sequences too (not scalars).  ``floats_only`` keeps float32 /
    float64 fields, the "usable signals" when searching a bag.
    """
    out: list[tuple[str, str]] = []
    _walk_fields(store, msgtype, "", 0, out, floats_only)
    return out


def resolve_field(store, spec: FieldSpec, msgtype: str) -> tuple[FieldSpec, Callable[[Any], float]]:
    """Check that ``spec`` names a numeric scalar of ``msgtype``; return it and a getter.

    With no field, the message's only float field (``std_msgs/Float64.data``,
    ``msg_defs/StampedScalar.value``) is taken; several candidates are an error
    that lists them.  A field inside an optional message (``T[<=1]``, e.g. a
    service event's ``request.float64_value``) reads NaN when it is absent.

    Returns
    -------
    (FieldSpec, callable)
        The spec with its field filled in, and ``getter(message) -> number``.

    Raises
    ------
    BagError
        Missing field, non-numeric field (string, bool, array, message), or
        an ambiguous default.
    """
    from rosbags.typesys.base import Nodetype

    if not spec.field:
        floats = [p for p, _ in numeric_fields(store, msgtype, floats_only=True)]
        top = [p for p in floats if "." not in p]
        if len(top) == 1:
            spec = FieldSpec(spec.topic, top[0])
        elif len(floats) == 1:
            spec = FieldSpec(spec.topic, floats[0])
        else:
            listed = ", ".join(f"{spec.topic}.{p}" for p in floats) or "none"
            raise BagError(f"{spec.topic} ({msgtype}) has no single numeric value; "
                           f"name a field: {listed}")
    current = msgtype
    parts = spec.field.split(".")
    optional: list[int] = []  # indices of parts that are T[<=1] sequences
    for i, name in enumerate(parts):
        _, fields = store.fielddefs[current]
        desc = dict(fields).get(name)
        where = ".".join(parts[: i + 1])
        if desc is None:
            avail = ", ".join(p for p, _ in numeric_fields(store, msgtype)) or "none"
            raise BagError(f"{spec.topic} ({msgtype}) has no field {where!r}; "
                           f"numeric fields: {avail}")
        kind, detail = desc
        last = i == len(parts) - 1
        if kind == Nodetype.BASE:
            typ = detail[0]
            if not last:
                raise BagError(f"field {where!r} of {spec.topic} ({msgtype}) is a {typ}, "
                               f"it has no field {parts[i + 1]!r}")
            if typ not in NUMERIC_TYPES:
                raise BagError(f"field {where!r} of {spec.topic} ({msgtype}) is a {typ}, "
                               "not a number")
        elif kind == Nodetype.NAME:
            if last:
                raise BagError(f"field {where!r} of {spec.topic} ({msgtype}) is a message "
                               f"({detail}), not a number")
            current = detail
        elif _optional_message(kind, detail) and not last:
            optional.append(i)
            current = detail[0][1]
        else:
            raise BagError(f"field {where!r} of {spec.topic} ({msgtype}) is an array, "
                           "not a scalar number")
    if not optional:
        return spec, operator.attrgetter(spec.field)
    steps = [(name, i in optional) for i, name in enumerate(parts)]

    def get(msg) -> float:
        value = msg
        for name, opt in steps:
            value = getattr(value, name)
            if opt:
                if not len(value):
                    return math.nan
                value = value[0]
        return value

    return spec, get


# --------------------------------------------------------------------------
# reading


@dataclass
class TopicInfo:
    """One topic of a bag.

    Attributes
    ----------
    name, msgtype : str
        Topic name and ROS type (``pkg/msg/Name``).
    count : int
        Messages stored.
    offered_qos : list of rosbags.interfaces.Qos
        QoS profiles offered by the recorded publishers.
    type_hash : str
        RIHS01 type description hash recorded ('' if none).
    decodable : bool
        True if the messages can be decoded.
    note : str
        Why not, or which definition is used ('' when nothing to say).
    """

    name: str
    msgtype: str
    count: int = 0
    offered_qos: list = field(default_factory=list)
    type_hash: str = ""
    decodable: bool = False
    note: str = ""
    msgdef: Any = None


def _storage_kind(path: Path) -> Optional[tuple[str, bool]]:
    """('mcap'|'sqlite3', compressed) from a file name, or None."""
    name = path.name
    compressed = name.endswith(".zstd")
    if compressed:
        name = name[: -len(".zstd")]
    if name.endswith(".mcap"):
        return "mcap", compressed
    if name.endswith(".db3"):
        return "sqlite3", compressed
    return None


_SPLIT_RE = re.compile(r"^(?P<stem>.*)_(?P<index>\d+)\.(mcap|db3)(\.zstd)?$")


def _split_index(path: Path) -> int:
    m = _SPLIT_RE.match(path.name)
    return int(m.group("index")) if m else -1


def _split_names(files: Sequence[Path]) -> bool:
    """True if ``files`` are named as rosbag2 names the parts of one split bag:
    ``<name>_0``, ``<name>_1``, ... (same name, consecutive from 0)."""
    matches = [_SPLIT_RE.match(f.name) for f in files]
    if not all(matches):
        return False
    if len({m.group("stem") for m in matches}) != 1:
        return False
    return sorted(int(m.group("index")) for m in matches) == list(range(len(files)))


def _check_magic(path: Path, kind: str, compressed: bool) -> None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise BagError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if compressed:
        if not head.startswith(_ZSTD_MAGIC):
            raise BagError(f"{path}: not a zstd-compressed file (corrupt or wrong name)")
        return
    if kind == "mcap" and not head.startswith(_MCAP_MAGIC):
        what = "empty" if not head else "not an MCAP file (bad magic)"
        raise BagError(f"{path}: {what}")
    if kind == "sqlite3" and not head.startswith(_SQLITE_MAGIC):
        what = "empty" if not head else "not an sqlite3 database (bad header)"
        raise BagError(f"{path}: {what}")


def _zstd_decompress_file(src: Path, dst: Path) -> None:
    import zstandard

    try:
        with open(src, "rb") as fin, open(dst, "wb") as fout:
            zstandard.ZstdDecompressor().copy_stream(fin, fout)
    except zstandard.ZstdError as exc:
        raise BagError(f"{src}: corrupt zstd data: {exc}") from None


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) < 300 else text[:297] + "..."


class BagReader:
    """An open rosbag2 bag (read-only).

    Parameters
    ----------
    path : str or Path
        Bag directory, or a single ``.mcap`` / ``.db3`` (optionally
        ``.zstd``) file.

    Attributes
    ----------
    path : Path
    storage : str
        'mcap' or 'sqlite3'.
    files : list of Path
        The storage files read.
    compression : str
        '' or 'file' / 'message' (zstd).
    version : int or None
        ``metadata.yaml`` version (None without metadata).
    topics : dict[str, TopicInfo]
    notes : list of str
        Things worth telling the user (unknown types skipped, quirks).

    Raises
    ------
    BagError
        Missing path, not a bag, corrupt or truncated files, unsupported
        storage or compression.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.notes: list[str] = []
        self.files: list[Path] = []
        self.storage = ""
        self.compression = ""
        self.version: Optional[int] = None
        self.topics: dict[str, TopicInfo] = {}
        self.start_ns = 0
        self.end_ns = 0
        self._stack = ExitStack()
        self._storages: list = []
        self._tmp: Optional[Path] = None
        self._decoders: dict[str, tuple[Any, str]] = {}
        try:
            self._open()
        except BagError:
            self.close()
            raise
        except Exception as exc:  # noqa: BLE001 - any library failure becomes one line
            self.close()
            raise BagError(f"{self.path}: cannot read bag: {_one_line(exc)}") from None

    # ------------------------------------------------------------------ open
    def _open(self) -> None:
        p = self.path
        if not p.exists():
            raise BagError(f"{p}: no such file or directory")
        meta_topics: dict[str, dict] = {}
        split_check = False
        if p.is_dir():
            meta = p / "metadata.yaml"
            if meta.is_file():
                entries, meta_topics = self._read_metadata(meta)
            else:
                entries = []
                for f in sorted(p.iterdir()):
                    kind = _storage_kind(f)
                    if kind is not None and f.is_file():
                        entries.append((f, kind[0], kind[1]))
                if not entries:
                    raise BagError(f"{p}: not a rosbag2 bag (no metadata.yaml and no .mcap "
                                   "or .db3 file)")
                kinds = {k for _, k, _ in entries}
                if len(kinds) > 1:
                    raise BagError(f"{p}: no metadata.yaml and both .mcap and .db3 files; "
                                   "give one file")
                if len(entries) > 1 and not _split_names([f for f, _, _ in entries]):
                    names = ", ".join(f.name for f, _, _ in entries[:6])
                    raise BagError(
                        f"{p}: no metadata.yaml and {len(entries)} data files ({names}"
                        f"{', ...' if len(entries) > 6 else ''}) that are not the parts of one "
                        "split bag (<name>_0, <name>_1, ...): give one file, e.g. "
                        f"{entries[0][0]}")
                self.notes.append(f"{p} has no metadata.yaml: reading "
                                  f"{', '.join(f.name for f, _, _ in entries)} directly")
                split_check = len(entries) > 1
        elif p.is_file():
            kind = _storage_kind(p)
            if kind is None:
                raise BagError(f"{p}: not a rosbag2 bag (expected a bag directory or a .mcap "
                               "or .db3 file)")
            entries = [(p, kind[0], kind[1])]
        else:
            raise BagError(f"{p}: not a file or directory")
        self.storage = entries[0][1]
        for f, kind, compressed in entries:
            self._open_storage(f, kind, compressed)
        if split_check:
            self._check_split_times()
        self._collect_topics(meta_topics)

    def _check_split_times(self) -> None:
        """Parts of a split bag follow each other in time; refuse files that overlap."""
        spans = []
        for f, reader in self._storages:
            meta = reader.metadata
            if meta.message_count:
                spans.append((meta.start_time, meta.end_time, f))
        spans.sort(key=lambda item: _split_index(item[2]))
        for (_, end, f0), (start, _, f1) in zip(spans, spans[1:]):
            if start < end:
                raise BagError(f"{self.path}: no metadata.yaml, and {f1.name} starts before "
                               f"{f0.name} ends: not the parts of one split bag; give one file")

    def _read_metadata(self, meta: Path):
        from ruamel.yaml import YAML
        from ruamel.yaml.error import YAMLError

        try:
            doc = YAML(typ="safe").load(meta.read_text())
        except (OSError, UnicodeDecodeError) as exc:
            raise BagError(f"{meta}: cannot read: {_one_line(exc)}") from None
        except YAMLError as exc:
            raise BagError(f"{meta}: corrupt YAML: {_one_line(exc)}") from None
        info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
        if not isinstance(info, dict):
            raise BagError(f"{meta}: not rosbag2 metadata (no rosbag2_bagfile_information)")
        try:
            self.version = int(info["version"])
            storage = str(info["storage_identifier"])
            rel = [str(x) for x in info["relative_file_paths"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise BagError(f"{meta}: incomplete rosbag2 metadata: missing or bad "
                           f"{_one_line(exc)}") from None
        if storage not in STORAGES:
            raise BagError(f"{meta}: storage {storage!r} not supported (mcap, sqlite3)")
        mode = str(info.get("compression_mode") or "").lower()
        fmt = str(info.get("compression_format") or "").lower()
        if mode in ("", "none"):
            mode = ""
        elif mode not in ("file", "message"):
            raise BagError(f"{meta}: compression mode {mode!r} not supported")
        elif fmt != "zstd":
            raise BagError(f"{meta}: compression format {fmt!r} not supported (zstd only)")
        self.compression = mode
        entries = []
        for r in rel:
            f = self.path / Path(r).name
            if not f.is_file():
                raise BagError(f"{meta}: lists {r!r}, which is missing from {self.path}")
            compressed = mode == "file" or f.name.endswith(".zstd")
            entries.append((f, storage, compressed))
        if not entries:
            raise BagError(f"{meta}: lists no storage file")
        topics: dict[str, dict] = {}
        for item in info.get("topics_with_message_count") or []:
            try:
                tm = item["topic_metadata"]
                topics[str(tm["name"])] = {"type": str(tm["type"]),
                                           "qos": tm.get("offered_qos_profiles", ""),
                                           "hash": str(tm.get("type_description_hash") or ""),
                                           "count": int(item.get("message_count", 0))}
            except (KeyError, TypeError, ValueError):
                raise BagError(f"{meta}: malformed topic entry {item!r}") from None
        return entries, topics

    def _tmpdir(self) -> Path:
        if self._tmp is None:
            tmp = tempfile.TemporaryDirectory(prefix="phaser-bag-")
            self._stack.enter_context(tmp)
            self._tmp = Path(tmp.name)
        return self._tmp

    def _open_storage(self, f: Path, kind: str, compressed: bool) -> None:
        from rosbags.rosbag2.storage_mcap import McapReader
        from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

        _check_magic(f, kind, compressed)
        local = f
        if compressed:
            name = f.name[: -len(".zstd")] if f.name.endswith(".zstd") else f.name
            local = self._tmpdir() / name
            _zstd_decompress_file(f, local)
            _check_magic(local, kind, False)
        reader = (McapReader if kind == "mcap" else Sqlite3Reader)(local)
        try:
            reader.open()
        except Exception as exc:  # noqa: BLE001
            raise BagError(f"{f}: corrupt or truncated {kind} file: {_one_line(exc)}") from None
        self._stack.callback(reader.close)
        self.files.append(f)
        self._storages.append((f, reader))
        meta = reader.metadata
        if meta.message_count:
            start = meta.start_time
            end = meta.end_time
            self.start_ns = start if not self.end_ns else min(self.start_ns, start)
            self.end_ns = max(self.end_ns, end)

    def _collect_topics(self, meta_topics: dict[str, dict]) -> None:
        from rosbags.rosbag2.metadata import parse_qos

        for _, reader in self._storages:
            for c in reader.connections:
                t = self.topics.get(c.topic)
                if t is None:
                    t = self.topics[c.topic] = TopicInfo(c.topic, c.msgtype)
                elif t.msgtype != c.msgtype:
                    self.notes.append(f"{c.topic} holds two types ({t.msgtype}, {c.msgtype}); "
                                      f"only {t.msgtype} is read")
                    continue
                t.count += c.msgcount
                if not t.offered_qos:
                    t.offered_qos = list(getattr(c.ext, "offered_qos_profiles", []) or [])
                t.type_hash = t.type_hash or c.digest or _mcap_type_hash(reader, c.id)
                if t.msgdef is None and c.msgdef.data:
                    t.msgdef = c.msgdef
        for name, m in meta_topics.items():
            t = self.topics.get(name)
            if t is None:  # listed in metadata.yaml only (no message)
                t = self.topics[name] = TopicInfo(name, m["type"])
            if not t.offered_qos and m["qos"]:
                try:
                    t.offered_qos = parse_qos(m["qos"])
                except Exception:  # noqa: BLE001 - QoS text is informative only
                    pass
            t.type_hash = t.type_hash or m["hash"]
        self._store = make_typestore()
        for t in self.topics.values():
            self._prepare_decoder(t)

    def _prepare_decoder(self, t: TopicInfo) -> None:
        store = self._store
        known = t.msgtype in store.fielddefs or register_installed(store, t.msgtype)
        if known:
            ours = _safe_hash(store, t.msgtype)
            if not t.type_hash or not ours or t.type_hash == ours:
                t.decodable = True
                self._decoders[t.name] = (store, t.msgtype)
                return
            # the bag says the data was written with another definition
            alt = self._alt_store(t)
            if alt is not None and _safe_hash(alt, t.msgtype) == t.type_hash:
                t.decodable = True
                t.note = ("decoded with the definition stored in the bag (its type hash "
                          "differs from the installed one)")
                self._decoders[t.name] = (alt, t.msgtype)
            else:
                t.decodable = True
                t.note = (f"type hash {t.type_hash} differs from the installed {t.msgtype} "
                          f"({ours}); decoding with the installed definition")
                self._decoders[t.name] = (store, t.msgtype)
            self.notes.append(f"{t.name}: {t.note}")
            return
        if t.msgdef is not None:
            try:
                types = _stored_types(t.msgtype, t.msgdef)
                new = {k: v for k, v in types.items() if k not in store.fielddefs}
                if new:
                    store.register(new)
            except Exception:  # noqa: BLE001 - an unparsable definition = unknown type
                pass
            if t.msgtype in store.fielddefs and _resolvable(store, t.msgtype):
                t.decodable = True
                t.note = "decoded with the definition stored in the bag"
                self._decoders[t.name] = (store, t.msgtype)
                return
        t.decodable = False
        t.note = f"unknown message type {t.msgtype} (no usable definition installed or stored)"
        self.notes.append(f"skipping {t.name}: {t.note}: skipped (unknown type)")

    def _alt_store(self, t: TopicInfo):
        from rosbags.typesys import Stores, get_typestore

        if t.msgdef is None:
            return None
        try:
            alt = get_typestore(Stores.EMPTY)
            alt.register(_stored_types(t.msgtype, t.msgdef))
            return alt if _resolvable(alt, t.msgtype) else None
        except Exception:  # noqa: BLE001
            return None

    # ----------------------------------------------------------------- close
    def close(self) -> None:
        """Close the storage files and remove temporary decompressed copies."""
        self._storages = []
        self._stack.close()

    def __enter__(self) -> "BagReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -------------------------------------------------------------- messages
    @property
    def message_count(self) -> int:
        """Total number of stored messages."""
        return sum(t.count for t in self.topics.values())

    @property
    def typestore(self):
        """The typestore decoding this bag's messages."""
        return self._store

    def resolve_topic(self, name: str) -> str:
        """The bag's name for topic ``name``: itself, or the same name with or
        without the leading ``/`` (bags written by other tools may hold
        relative names such as ``AAA``; :func:`parse_spec` makes names
        absolute).  Returns ``name`` when neither is in the bag."""
        if name in self.topics:
            return name
        other = name[1:] if name.startswith("/") else "/" + name
        return other if other in self.topics else name

    def topic(self, name: str) -> TopicInfo:
        """Return the TopicInfo of ``name``; BagError naming the bag's topics if absent."""
        name = self.resolve_topic(name)
        t = self.topics.get(name)
        if t is None:
            have = ", ".join(sorted(self.topics)) or "none"
            raise BagError(f"{self.path}: no topic {name} in the bag (topics: {have})")
        return t

    def messages(self, topics: Optional[Iterable[str]] = None
                 ) -> Iterator[tuple[str, int, bytes]]:
        """Yield ``(topic, timestamp_ns, serialized_cdr)`` in time order.

        Parameters
        ----------
        topics : iterable of str, optional
            Topics to read (default: all).  Messages of one topic keep their
            stored order (ties in time are not reordered).

        Raises
        ------
        BagError
            Corrupt data met while reading (names the file).
        """
        wanted = None if topics is None else {self.resolve_topic(t) for t in topics}
        iters = []
        for order, (f, reader) in enumerate(self._storages):
            conns = [c for c in reader.connections
                     if (wanted is None or c.topic in wanted)
                     and self.topics.get(c.topic) is not None
                     and self.topics[c.topic].msgtype == c.msgtype]
            if conns:
                iters.append(self._iter_storage(f, reader, conns, order))
        decompress = None
        if self.compression == "message":
            import zstandard

            dctx = zstandard.ZstdDecompressor()

            def decompress(data: bytes, _d=dctx) -> bytes:
                return _d.decompressobj().decompress(bytes(data))
        merged = iters[0] if len(iters) == 1 else heapq.merge(*iters)
        for ts, _order, _seq, topic, data in merged:
            if decompress is not None:
                try:
                    data = decompress(data)
                except Exception as exc:  # noqa: BLE001
                    raise BagError(f"{self.path}: corrupt compressed message on {topic}: "
                                   f"{_one_line(exc)}") from None
            yield topic, ts, data

    @staticmethod
    def _iter_storage(f: Path, reader, conns, order: int):
        """Messages of one storage file; at its end the number read per topic
        is checked against the file's index (MCAP chunks without CRC decode
        damaged data into fewer records without any error)."""
        seq = 0
        seen: dict[int, int] = {}
        try:
            for conn, ts, data in reader.messages(conns):
                seen[conn.id] = seen.get(conn.id, 0) + 1
                yield ts, order, seq, conn.topic, data
                seq += 1
        except BagError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise BagError(f"{f}: corrupt or truncated data after {seq} messages: "
                           f"{_one_line(exc)}") from None
        for c in conns:
            if c.msgcount and seen.get(c.id, 0) != c.msgcount:
                raise BagError(f"{f}: corrupt data: read {seen.get(c.id, 0)} of the "
                               f"{c.msgcount} messages its index lists on {c.topic}")

    def decoder(self, topic: str) -> Callable[[bytes], Any]:
        """Return ``decode(raw) -> message`` for ``topic``.

        Raises
        ------
        BagError
            The topic is absent or its type cannot be decoded.
        """
        t = self.topic(topic)
        if not t.decodable:
            raise BagError(f"{self.path}: cannot decode {topic}: {t.note}")
        store, msgtype = self._decoders[t.name]
        deser = store.deserialize_cdr

        def decode(raw: bytes) -> Any:
            try:
                return deser(raw, msgtype)
            except Exception as exc:  # noqa: BLE001
                raise BagError(f"{self.path}: corrupt {msgtype} message on {topic}: "
                               f"{_one_line(exc)}") from None

        return decode

    def store_for(self, topic: str):
        """The typestore used for ``topic`` (for field resolution)."""
        self.decoder(topic)
        return self._decoders[self.resolve_topic(topic)][0]


def _mcap_type_hash(reader, channel_id: int) -> str:
    """``topic_type_hash`` of an MCAP channel's metadata (Jazzy's rosbag2 writes it;
    rosbags 0.11 does not read it); '' if absent or not MCAP."""
    channels = getattr(reader, "channels", None)
    channel = channels.get(channel_id) if isinstance(channels, dict) else None
    meta = getattr(channel, "metadata", b"") or b""
    pos = 0
    try:
        while pos + 4 <= len(meta):
            n = int.from_bytes(meta[pos:pos + 4], "little")
            key = meta[pos + 4:pos + 4 + n].decode()
            pos += 4 + n
            n = int.from_bytes(meta[pos:pos + 4], "little")
            value = meta[pos + 4:pos + 4 + n].decode()
            pos += 4 + n
            if key == "topic_type_hash":
                return value
    except UnicodeDecodeError:
        return ""
    return ""


def _safe_hash(store, msgtype: str) -> str:
    try:
        return store.hash_rihs01(msgtype)
    except Exception:  # noqa: BLE001
        return ""


def open_bag(path: str | os.PathLike) -> BagReader:
    """Open a bag for reading (see :class:`BagReader`)."""
    return BagReader(path)


# --------------------------------------------------------------------------
# writing


def _writer_classes():
    """rosbags' Writer with an MCAP storage that also stores ``topic_type_hash``.

    Jazzy's rosbag2 MCAP plugin writes two channel metadata keys,
    ``offered_qos_profiles`` and ``topic_type_hash``, and reads the hash
    back from the second (``ros2 bag info`` on a lone ``.mcap`` file);
    rosbags 0.11 writes only the first.
    """
    from rosbags.interfaces import ConnectionExtRosbag2
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.storage_mcap import Channel, McapWriter, write_channel, write_string

    class _McapStorage(McapWriter):
        def add_connection(self, connection, offered_qos_profiles: str) -> None:
            metadata = _io.BytesIO()
            write_string(metadata, "offered_qos_profiles")
            write_string(metadata, offered_qos_profiles)
            write_string(metadata, "topic_type_hash")
            write_string(metadata, connection.digest or "")
            ext = connection.ext
            assert isinstance(ext, ConnectionExtRosbag2)
            self.channels.append(Channel(connection.id, connection.msgtype, connection.topic,
                                         ext.serialization_format, metadata.getvalue()))
            self.channel_stats[connection.id] = 0
            write_channel(self.chunk.bio, self.channels[-1], self.schemas)

    class _Writer(Writer):
        STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _McapStorage}

    return _Writer


class BagWriter:
    """Write a version-9 rosbag2 bag (directory with ``metadata.yaml``).

    Parameters
    ----------
    path : str or Path
        Bag directory to create; it must not exist.
    storage : {'mcap', 'sqlite3'}
        Storage plugin (MCAP is Jazzy's default).
    compression_mode : {'none', 'file', 'message'}
        zstd compression as ``ros2 bag record --compression-mode``.
    storage_preset : {'none', 'zstd_fast', 'zstd_small'}
        MCAP only: zstd-compressed chunks (``--storage-preset-profile``).
    typestore : optional
        Typestore generating the message definitions (default
        :func:`make_typestore`, extended from installed ``.msg`` files).

    Notes
    -----
    Messages are written in the order given; their timestamps (receive
    times, ns since the epoch) go into the storage index.  Use as a context
    manager or call :meth:`close`; on an exception inside ``with`` the bag
    is still closed so that what was recorded stays readable.
    """

    def __init__(self, path: str | os.PathLike, storage: str = "mcap", *,
                 compression_mode: str = "none", storage_preset: str = "none",
                 typestore=None) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin

        self.path = Path(path)
        if storage not in STORAGES:
            raise BagError(f"storage {storage!r} not supported; expected one of {STORAGES}")
        if compression_mode not in COMPRESSION_MODES:
            raise BagError(f"compression mode {compression_mode!r} not supported; expected "
                           f"one of {COMPRESSION_MODES}")
        if storage_preset not in ("none", "zstd_fast", "zstd_small"):
            raise BagError(f"storage preset {storage_preset!r} not supported; expected none, "
                           "zstd_fast or zstd_small")
        if storage_preset != "none" and storage != "mcap":
            raise BagError(f"storage preset {storage_preset!r} applies to mcap only")
        if storage_preset != "none" and compression_mode != "none":
            raise BagError("choose either a zstd storage preset or a compression mode")
        if self.path.exists():
            raise BagError(f"{self.path}: already exists; not overwriting")
        if not self.path.parent.is_dir():
            raise BagError(f"{self.path.parent}: no such directory")
        self.storage = storage
        self.store = typestore if typestore is not None else make_typestore()
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = _writer_classes()(self.path, version=METADATA_VERSION,
                                         storage_plugin=plugin)
        if compression_mode != "none":
            mode = CompressionMode.FILE if compression_mode == "file" else CompressionMode.MESSAGE
            self._writer.set_compression(mode, CompressionFormat.ZSTD)
        elif storage_preset != "none":
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._conns: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.closed = False
        try:
            self._writer.open()
        except Exception as exc:  # noqa: BLE001
            raise BagError(f"{self.path}: cannot create bag: {_one_line(exc)}") from None

    def add_topic(self, name: str, msgtype: str, offered_qos: Sequence = (),
                  type_hash: str = "") -> str:
        """Declare a topic; return a note ('' if none) about its definition.

        Parameters
        ----------
        name, msgtype : str
            Absolute topic name; ROS type ``pkg/msg/Name``.
        offered_qos : sequence of rosbags.interfaces.Qos
            QoS profiles offered by its publishers.
        type_hash : str
            RIHS01 hash as reported by the graph; if the type's definition is
            known, the computed hash is stored (and a mismatch reported).

        Raises
        ------
        BagError
            Topic added twice, or a type with neither definition nor hash.
        """
        if name in self._conns:
            raise BagError(f"topic {name} added twice")
        note = ""
        store = self.store
        known = msgtype in store.fielddefs or register_installed(store, msgtype)
        if known:
            msgdef, _ = store.generate_msgdef(msgtype, ros_version=2)
            rihs = store.hash_rihs01(msgtype)
            if type_hash and type_hash != rihs:
                note = (f"{name}: publishers report type hash {type_hash}, the installed "
                        f"{msgtype} hashes to {rihs}; storing the publishers' hash")
                rihs = type_hash
        elif type_hash:
            msgdef, rihs = "", type_hash
            note = f"{name}: no definition of {msgtype} found; stored without one"
        else:
            raise BagError(f"{name}: no definition and no type hash for {msgtype}")
        self._conns[name] = self._writer.add_connection(
            name, msgtype, msgdef=msgdef, rihs01=rihs, offered_qos_profiles=list(offered_qos))
        self.counts[name] = 0
        return note

    def write(self, name: str, timestamp_ns: int, data: bytes | memoryview) -> None:
        """Append one serialized message of topic ``name`` stamped ``timestamp_ns``."""
        self._writer.write(self._conns[name], int(timestamp_ns), data)
        self.counts[name] += 1

    def close(self) -> None:
        """Finish the storage files and write ``metadata.yaml`` (idempotent).

        rosbags writes ``metadata.yaml`` with sorted keys and long values
        folded onto the next line; it is then rewritten in the layout of
        Jazzy's rosbag2 (its key order, one value per line, ``custom_data:
        ~``, ``ros_distro`` of the running ROS, default ``jazzy``) with the
        same content.
        """
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.close()
            meta = self.path / "metadata.yaml"
            from ruamel.yaml import YAML

            info = YAML(typ="safe").load(meta.read_text())["rosbag2_bagfile_information"]
            info["ros_distro"] = os.environ.get("ROS_DISTRO") or "jazzy"
            tmp = meta.with_suffix(".yaml.tmp")
            tmp.write_text(jazzy_metadata_yaml(info))
            tmp.replace(meta)
        except Exception as exc:  # noqa: BLE001
            raise BagError(f"{self.path}: cannot finish bag: {_one_line(exc)}") from None

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def convert_bag(src: str | os.PathLike, dst: str | os.PathLike, storage: str = "mcap", *,
                compression_mode: str = "none", storage_preset: str = "none",
                topics: Optional[Iterable[str]] = None) -> dict[str, int]:
    """Copy a bag into a new version-9 bag with another storage or compression.

    Messages are copied serialized, with their timestamps, offered QoS
    profiles and type hashes.  Returns the per-topic message counts written.

    Raises
    ------
    BagError
        Unreadable source, existing destination.
    """
    with BagReader(src) as reader:
        names = sorted(reader.topics) if topics is None else list(topics)
        for name in names:
            reader.topic(name)
        with BagWriter(dst, storage, compression_mode=compression_mode,
                       storage_preset=storage_preset, typestore=reader.typestore) as writer:
            for name in names:
                t = reader.topics[name]
                writer.add_topic(name, t.msgtype, t.offered_qos, t.type_hash)
            for topic, ts, data in reader.messages(names):
                writer.write(topic, ts, data)
            return dict(writer.counts)


# --------------------------------------------------------------------------
# metadata.yaml in rosbag2's layout

_PLAIN = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_/.-")
_YAML_WORDS = frozenset(("true", "false", "yes", "no", "on", "off", "null", "y", "n"))


def _scalar(value: Any) -> str:
    import json

    if value is None:
        return "~"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    text = str(value)
    if (text and set(text) <= _PLAIN and text.lower() not in _YAML_WORDS
            and not text[0].isdigit() and text[0] not in "-."):
        return text
    return json.dumps(text)


def _time(lines: list[str], ind: str, key: str, sub: str, value: int) -> None:
    lines.append(f"{ind}{key}:")
    lines.append(f"{ind}  {sub}: {int(value)}")


def jazzy_metadata_yaml(info: dict) -> str:
    """Render ``rosbag2_bagfile_information`` as Jazzy's rosbag2 writes it.

    Key order and nesting follow rosbag2_storage's YAML encoder (``yaml.hpp``
    of the jazzy branch); version-9 QoS profiles are a sequence of maps with
    enum names (``keep_last``, ``reliable``, ...).
    """
    out = ["rosbag2_bagfile_information:"]
    i1, i2 = "  ", "    "
    out.append(f"{i1}version: {int(info['version'])}")
    out.append(f"{i1}storage_identifier: {_scalar(info['storage_identifier'])}")
    _time(out, i1, "duration", "nanoseconds", info["duration"]["nanoseconds"])
    _time(out, i1, "starting_time", "nanoseconds_since_epoch",
          info["starting_time"]["nanoseconds_since_epoch"])
    out.append(f"{i1}message_count: {int(info['message_count'])}")
    topics = info.get("topics_with_message_count") or []
    if not topics:
        out.append(f"{i1}topics_with_message_count: []")
    else:
        out.append(f"{i1}topics_with_message_count:")
    for item in topics:
        tm = item["topic_metadata"]
        out.append(f"{i2}- topic_metadata:")
        t = i2 + "    "
        out.append(f"{t}name: {_scalar(tm['name'])}")
        out.append(f"{t}type: {_scalar(tm['type'])}")
        out.append(f"{t}serialization_format: {_scalar(tm['serialization_format'])}")
        qos = tm.get("offered_qos_profiles") or []
        if not qos:
            out.append(f"{t}offered_qos_profiles: []")
        else:
            out.append(f"{t}offered_qos_profiles:")
        for q in qos:
            q0 = t + "  - "
            qi = t + "    "
            out.append(f"{q0}history: {_scalar(q['history'])}")
            out.append(f"{qi}depth: {int(q['depth'])}")
            out.append(f"{qi}reliability: {_scalar(q['reliability'])}")
            out.append(f"{qi}durability: {_scalar(q['durability'])}")
            for key in ("deadline", "lifespan"):
                out.append(f"{qi}{key}:")
                out.append(f"{qi}  sec: {int(q[key]['sec'])}")
                out.append(f"{qi}  nsec: {int(q[key]['nsec'])}")
            out.append(f"{qi}liveliness: {_scalar(q['liveliness'])}")
            out.append(f"{qi}liveliness_lease_duration:")
            out.append(f"{qi}  sec: {int(q['liveliness_lease_duration']['sec'])}")
            out.append(f"{qi}  nsec: {int(q['liveliness_lease_duration']['nsec'])}")
            out.append(f"{qi}avoid_ros_namespace_conventions: "
                       f"{_scalar(bool(q['avoid_ros_namespace_conventions']))}")
        out.append(f"{t}type_description_hash: {_scalar(tm.get('type_description_hash') or '')}")
        out.append(f"{i2}  message_count: {int(item['message_count'])}")
    out.append(f"{i1}compression_format: {_scalar(info.get('compression_format') or '')}")
    out.append(f"{i1}compression_mode: {_scalar(info.get('compression_mode') or '')}")
    out.append(f"{i1}relative_file_paths:")
    for rel in info["relative_file_paths"]:
        out.append(f"{i2}- {_scalar(rel)}")
    files = info.get("files") or []
    out.append(f"{i1}files:" if files else f"{i1}files: []")
    for f in files:
        out.append(f"{i2}- path: {_scalar(f['path'])}")
        _time(out, i2 + "  ", "starting_time", "nanoseconds_since_epoch",
              f["starting_time"]["nanoseconds_since_epoch"])
        _time(out, i2 + "  ", "duration", "nanoseconds", f["duration"]["nanoseconds"])
        out.append(f"{i2}  message_count: {int(f['message_count'])}")
    custom = info.get("custom_data") or {}
    if not custom:
        out.append(f"{i1}custom_data: ~")
    else:
        out.append(f"{i1}custom_data:")
        for key, value in custom.items():
            out.append(f"{i2}{_scalar(key)}: {_scalar(value)}")
    out.append(f"{i1}ros_distro: {_scalar(info.get('ros_distro') or '')}")
    return "\n".join(out) + "\n"
