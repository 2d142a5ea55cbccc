"""``phaser-ros analyze`` on bags written by other ROS tools, without ROS.

The bags are written here with the rosbags library the way rosbag2 and its
tests write them (the tool under test is not used to make them):

* relative topic names (rosbag2's test bags use ``AAA``, ``BBB``; converted
  bags ``b_basictypes``): ``--input AAA.data`` and the names the tool itself
  suggests work, with or without the leading ``/``;
* service-event topics (``*/_service_event``, ``pkg/srv/Name_Event``) decode
  from the ``.srv`` definition the bag stores, also with ``MSG:`` blocks of
  the types they use; their ``request.field`` / ``response.field`` are
  signals; the real rosbag2 bag ``services_mcap`` (tests/data/rosbag2) decodes;
* an undecodable topic is reported as "skipped (unknown type)", also when it
  leaves the bag without usable signal;
* a folder of several ``.mcap`` files without metadata is one split bag only
  when named and timed like one (``<name>_0``, ``<name>_1``, consecutive);
  unrelated files are refused with one clear line, exit status 2.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest

from phaser_ros.bag import analyze
from phaser_ros.bag.io import BagError, BagReader

from test_bag_io import REAL_BAGS, tree_state  # noqa: I001 - sibling test module

BASIC_TYPES = "\n".join(f"{t} {t}_value" for t in (
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string")) + "\n"
SEP = "=" * 80 + "\n"
NO_HASH = "RIHS01_" + "00" * 32
N, PERIOD, LAG = 400, 100, 5  # samples, samples per period, output lag (samples): 3 loops


def run_cli(capsys, *args) -> tuple[int, str, str]:
    code = analyze.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def _store():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _writer(path: Path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    return Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)


def _signal(k: int) -> tuple[float, float]:
    """(input, output): a sine and the same sine LAG samples later (a lagging loop)."""
    w = 2.0 * math.pi / PERIOD
    return math.sin(w * k), 0.8 * math.sin(w * (k - LAG))


def _t(k: int) -> int:
    return 1_700_000_000_000_000_000 + k * 10_000_000  # 100 Hz


# --- relative topic names ----------------------------------------------------------


@pytest.fixture(scope="module")
def relative_bag(tmp_path_factory) -> Path:
    from rosbags.typesys import get_types_from_msg

    path = tmp_path_factory.mktemp("relative") / "bag"
    store = _store()
    store.register(get_types_from_msg(BASIC_TYPES, "test_msgs/msg/BasicTypes"))
    Float64 = store.types["std_msgs/msg/Float64"]
    Basic = store.types["test_msgs/msg/BasicTypes"]
    with _writer(path) as w:
        aaa = w.add_connection("AAA", "std_msgs/msg/Float64", typestore=store)
        bbb = w.add_connection("BBB", "std_msgs/msg/Float64", typestore=store)
        basic = w.add_connection("b_basictypes", "test_msgs/msg/BasicTypes",
                                 msgdef=BASIC_TYPES, rihs01=NO_HASH)
        for k in range(N):
            u, y = _signal(k)
            w.write(aaa, _t(k), store.serialize_cdr(Float64(data=u), "std_msgs/msg/Float64"))
            w.write(bbb, _t(k) + 1000, store.serialize_cdr(Float64(data=y), "std_msgs/msg/Float64"))
            msg = Basic(**{f"{t}_value": 0 for t in ("byte", "int8", "uint8", "int16", "uint16",
                                                     "int32", "uint32", "int64", "uint64")},
                        bool_value=False, char_value=0, string_value="", float32_value=u,
                        float64_value=y)
            w.write(basic, _t(k) + 2000, store.serialize_cdr(msg, "test_msgs/msg/BasicTypes"))
    return path


def test_relative_topic_names_analyse_as_given(relative_bag, capsys):
    with BagReader(relative_bag) as bag:
        assert set(bag.topics) == {"AAA", "BBB", "b_basictypes"}
    for args in (("AAA.data", "BBB.data"), ("/AAA.data", "/BBB.data"), ("AAA", "BBB")):
        code, out, err = run_cli(capsys, relative_bag, "--input", args[0], "--output", args[1], "-q")
        assert code == 0, err
        assert "3 loops" in out, out


def test_the_suggested_relative_names_work(relative_bag, capsys):
    code, _, err = run_cli(capsys, relative_bag)
    assert code == 2 and err.count("\n") == 1
    assert "b_basictypes.float32_value" in err and "AAA.data" in err
    code, out, err = run_cli(capsys, relative_bag, "--input", "b_basictypes.float32_value",
                             "--output", "b_basictypes.float64_value", "-q")
    assert code == 0, err
    assert "b_basictypes.float32_value -> b_basictypes.float64_value" in out and "3 loops" in out


# --- service events ------------------------------------------------------------------


SERVICES = {
    # name: (stored definition, request fields, response fields)
    "example_interfaces/srv/AddTwoInts": ("int64 a\nint64 b\n---\nint64 sum\n", ("a", "b"), ("sum",)),
    "phaser_test/srv/Probe": ("geometry_msgs/Point target\nfloat64 gain\n---\nfloat64 reading\n"
                              + SEP + "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n",
                              ("target", "gain"), ("reading",)),
}


def _event_types(service: str, definition: str) -> dict:
    """The event type the way rosidl defines it (built independently of phaser_ros)."""
    from rosbags.typesys import get_types_from_msg
    from rosbags.typesys.base import Nodetype

    pkg, _, name = service.split("/")
    main = definition.split(SEP)[0]
    req, resp = main.split("---\n")
    tmp = f"{pkg}/msg/{name}"
    types = {}
    types.update(get_types_from_msg(req, tmp + "_Request"))
    types.update(get_types_from_msg(resp, tmp + "_Response"))
    types.update(get_types_from_msg(
        f"service_msgs/msg/ServiceEventInfo info\n{tmp}_Request[<=1] request\n"
        f"{tmp}_Response[<=1] response\n", tmp + "_Event"))
    rename = {f"{tmp}_{k}": f"{pkg}/srv/{name}_{k}" for k in ("Request", "Response", "Event")}

    def fix(d):
        if d[0] == Nodetype.NAME:
            return d[0], rename.get(d[1], d[1])
        if d[0] == Nodetype.SEQUENCE:
            return d[0], (fix(d[1][0]), d[1][1])
        return d

    return {rename.get(k, k): (c, [(f, fix(d)) for f, d in fs]) for k, (c, fs) in types.items()}


@pytest.fixture(scope="module")
def service_bag(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("services") / "bag"
    store = _store()
    for service, (definition, _, _) in SERVICES.items():
        store.register(_event_types(service, definition))
    with _writer(path) as w:
        add_t = "example_interfaces/srv/AddTwoInts_Event"
        probe_t = "phaser_test/srv/Probe_Event"
        add = w.add_connection("/add/_service_event", add_t,
                               msgdef=SERVICES["example_interfaces/srv/AddTwoInts"][0], rihs01=NO_HASH)
        probe = w.add_connection("/probe/_service_event", probe_t,
                                 msgdef=SERVICES["phaser_test/srv/Probe"][0], rihs01=NO_HASH)
        out = w.add_connection("/reading", "std_msgs/msg/Float64", typestore=store)
        T = store.types
        Info = T["service_msgs/msg/ServiceEventInfo"]
        Time = T["builtin_interfaces/msg/Time"]
        import numpy as np

        for k in range(N):
            u, y = _signal(k)
            sec, nsec = divmod(_t(k), 1_000_000_000)
            info = Info(event_type=0, stamp=Time(sec=sec, nanosec=nsec),
                        client_gid=np.zeros(16, dtype=np.uint8), sequence_number=k)
            ev = T[add_t](info=info, request=[T["example_interfaces/srv/AddTwoInts_Request"](a=k, b=2 * k)],
                          response=[])
            w.write(add, _t(k), store.serialize_cdr(ev, add_t))
            req = T["phaser_test/srv/Probe_Request"](
                target=T["geometry_msgs/msg/Point"](x=u, y=0.0, z=0.0), gain=1.0)
            ev = T[probe_t](info=info, request=[req], response=[])
            w.write(probe, _t(k), store.serialize_cdr(ev, probe_t))
            w.write(out, _t(k) + 1000, store.serialize_cdr(T["std_msgs/msg/Float64"](data=y),
                                                          "std_msgs/msg/Float64"))
    return path


def test_service_events_decode_from_the_stored_definitions(service_bag):
    with BagReader(service_bag) as bag:
        for name in ("/add/_service_event", "/probe/_service_event"):
            t = bag.topics[name]
            assert t.decodable and t.note == "decoded with the definition stored in the bag", t.note
        decode = bag.decoder("/add/_service_event")
        events = [decode(d) for _, _, d in bag.messages(["/add/_service_event"])]
        assert [(e.request[0].a, e.request[0].b) for e in events] == [(k, 2 * k) for k in range(N)]
        assert all(e.info.sequence_number == k and not e.response for k, e in enumerate(events))
        decode = bag.decoder("/probe/_service_event")
        first = decode(next(bag.messages(["/probe/_service_event"]))[2])
        assert first.request[0].target.x == _signal(0)[0] and first.request[0].gain == 1.0


def test_service_event_fields_are_signals(service_bag, capsys):
    code, _, err = run_cli(capsys, service_bag)
    assert code == 2
    assert "/probe/_service_event.request.target.x" in err
    assert "/probe/_service_event.response.reading" in err
    code, out, err = run_cli(capsys, service_bag, "--input", "/probe/_service_event.request.target.x",
                             "--output", "/reading", "-q")
    assert code == 0, err
    assert "3 loops" in out
    # an absent response reads NaN: those pairs are skipped, said so
    code, _, err = run_cli(capsys, service_bag, "--input", "/probe/_service_event.request.target.x",
                           "--output", "/probe/_service_event.response.reading")
    assert code == 2 and "no closed loop" in err and "in 0 samples" in err


def test_real_rosbag2_bag_with_service_events():
    path = REAL_BAGS / "services_mcap"
    before = tree_state(path)
    with BagReader(path) as bag:
        for name in ("/test_service1/_service_event", "/test_service2/_service_event"):
            t = bag.topics[name]
            assert t.msgtype == "test_msgs/srv/BasicTypes_Event" and t.decodable, t.note
            decode = bag.decoder(name)
            events = [decode(d) for _, _, d in bag.messages([name])]
            assert len(events) == 4
            # client side: REQUEST_SENT (0) carries the request, RESPONSE_RECEIVED (3) the response
            assert [e.info.event_type for e in events] == [0, 3, 0, 3]
            assert [(len(e.request), len(e.response)) for e in events] == [(1, 0), (0, 1)] * 2
            assert all(isinstance(e.request[0].float64_value, float) for e in events[::2])
    assert tree_state(path) == before


# --- unknown types -------------------------------------------------------------------


def test_unknown_type_is_skipped_with_the_promised_note(tmp_path, capsys):
    path = tmp_path / "bag"
    store = _store()
    with _writer(path) as w:
        vendor = w.add_connection("/vendor", "vendor_msgs/msg/Secret", msgdef="", rihs01=NO_HASH)
        text = w.add_connection("/text", "std_msgs/msg/String", typestore=store)
        for k in range(5):
            w.write(vendor, _t(k), b"\x00\x01\x00\x00\x07\x00\x00\x00")
            w.write(text, _t(k), store.serialize_cdr(store.types["std_msgs/msg/String"](data="x"),
                                                   "std_msgs/msg/String"))
    code, _, err = run_cli(capsys, path)
    assert code == 2 and err.count("\n") == 1, err
    assert "/vendor (vendor_msgs/msg/Secret, 5: skipped (unknown type))" in err
    assert "/text (std_msgs/msg/String, 5)" in err


# --- folders of .mcap files without metadata ------------------------------------------


def _single(path: Path, start_k: int, n: int) -> Path:
    """A one-file MCAP bag of AAA/BBB samples start_k..start_k+n; returns the .mcap file."""
    store = _store()
    F = store.types["std_msgs/msg/Float64"]
    with _writer(path) as w:
        a = w.add_connection("/AAA", "std_msgs/msg/Float64", typestore=store)
        b = w.add_connection("/BBB", "std_msgs/msg/Float64", typestore=store)
        for k in range(start_k, start_k + n):
            u, y = _signal(k)
            w.write(a, _t(k), store.serialize_cdr(F(data=u), "std_msgs/msg/Float64"))
            w.write(b, _t(k) + 1000, store.serialize_cdr(F(data=y), "std_msgs/msg/Float64"))
    (mcap,) = path.glob("*.mcap")
    return mcap


def test_unrelated_mcap_files_without_metadata_are_refused(tmp_path, capsys):
    folder = tmp_path / "downloads"
    folder.mkdir()
    shutil.copy(_single(tmp_path / "one", 0, N), folder / "run_monday.mcap")
    shutil.copy(_single(tmp_path / "two", 0, N), folder / "run_tuesday.mcap")
    with pytest.raises(BagError, match="not the parts of one split bag"):
        BagReader(folder)
    code, out, err = run_cli(capsys, folder, "--input", "/AAA", "--output", "/BBB")
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "run_monday.mcap, run_tuesday.mcap" in err and "give one file" in err
    # each file alone analyses
    code, out, err = run_cli(capsys, folder / "run_monday.mcap", "--input", "/AAA", "--output",
                             "/BBB", "-q")
    assert code == 0 and "3 loops" in out, err


def test_split_bag_parts_without_metadata_read_as_one(tmp_path, capsys):
    folder = tmp_path / "split"
    folder.mkdir()
    half = N // 2
    shutil.copy(_single(tmp_path / "p0", 0, half), folder / "run_0.mcap")
    shutil.copy(_single(tmp_path / "p1", half, N - half), folder / "run_1.mcap")
    with BagReader(folder) as bag:
        assert bag.topics["/AAA"].count == N
    code, out, err = run_cli(capsys, folder, "--input", "/AAA", "--output", "/BBB", "-q")
    assert code == 0 and "3 loops" in out, err
    # named like parts, but overlapping in time: not one split bag
    clash = tmp_path / "clash"
    clash.mkdir()
    shutil.copy(_single(tmp_path / "q0", 0, N), clash / "run_0.mcap")
    shutil.copy(_single(tmp_path / "q1", 0, N), clash / "run_1.mcap")
    code, _, err = run_cli(capsys, clash, "--input", "/AAA", "--output", "/BBB")
    assert code == 2 and err.count("\n") == 1 and "starts before run_0.mcap ends" in err
