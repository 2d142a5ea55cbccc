"""rosbag2 reading and writing (phaser_ros.bag.io), without ROS.

Properties checked
------------------
* Every form ``ros2 bag record`` produces reads to the *same* messages as the
  project's sample bag: MCAP and sqlite3 directories, zstd per file, per
  message and per MCAP chunk, a single ``.mcap`` / ``.db3`` / ``.mcap.zstd``
  file without ``metadata.yaml``, a directory of data files without it.
* What we write is a Jazzy version-9 bag: ``metadata.yaml`` decodes under the
  rules of rosbag2_storage's ``yaml.hpp`` (jazzy branch: key set per
  version, QoS as a sequence of maps with rmw enum names), MCAP channels
  carry ``offered_qos_profiles`` and ``topic_type_hash``, the stored type
  hashes equal rosidl's (the ``.json`` type descriptions installed with
  msg_defs) and the message definitions are ``ros2msg`` text.
* The real rosbag2 test bags (tests/data/rosbag2) read, including their
  quirks (QoS text not matching the data file, bogus stored definitions,
  types known only from stored definitions).
* Bad input is one BagError line naming the file: missing path, not a bag,
  empty / truncated / corrupt files (MCAP and sqlite3), corrupt
  metadata.yaml, a listed file missing; unknown types are notes, not errors.
* Reading writes nothing into the bag (file tree, sizes and mtimes unchanged).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import struct
import sys
from pathlib import Path

import pytest

from phaser_ros.bag.io import (
    BagError,
    BagReader,
    BagWriter,
    FieldSpec,
    convert_bag,
    jazzy_metadata_yaml,
    make_typestore,
    numeric_fields,
    parse_spec,
    resolve_field,
)

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "tests" / "data" / "sample_bag"
#: bags written by the real ROS 2 tools (ros2/rosbag2 test resources, Apache-2.0; see its README)
REAL_BAGS = REPO / "tests" / "data" / "rosbag2"
COUNTS = {"/controller_state": 1300, "/setpoint": 1300, "/displacement": 1300,
          "/hysteresis_metrics": 4}


def tree_state(path: Path) -> dict:
    """Names, sizes, mtimes and SHA-256 of everything under ``path``."""
    out = {}
    paths = [path] if path.is_file() else sorted(path.rglob("*"))
    for p in paths:
        st = p.stat()
        digest = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else ""
        out[str(p)] = (st.st_size, st.st_mtime_ns, digest)
    return out


def read_all(path) -> list:
    """(topic, timestamp, bytes) of every message."""
    with BagReader(path) as bag:
        return [(t, ts, bytes(d)) for t, ts, d in bag.messages()]


@pytest.fixture(scope="module")
def sample_messages():
    return read_all(SAMPLE)


@pytest.fixture(scope="module")
def variants(tmp_path_factory):
    """The sample converted to every storage / compression form."""
    base = tmp_path_factory.mktemp("variants")
    out = {}
    for name, kw in {
        "sqlite3": dict(storage="sqlite3"),
        "mcap_plain": dict(storage="mcap"),
        "mcap_file_zstd": dict(storage="mcap", compression_mode="file"),
        "mcap_message_zstd": dict(storage="mcap", compression_mode="message"),
        "sqlite3_file_zstd": dict(storage="sqlite3", compression_mode="file"),
        "sqlite3_message_zstd": dict(storage="sqlite3", compression_mode="message"),
    }.items():
        dst = base / name
        convert_bag(SAMPLE, dst, **kw)
        out[name] = dst
    single = base / "single"
    single.mkdir()
    out["single_mcap"] = single / "run.mcap"
    shutil.copy(SAMPLE / "sample_bag.mcap", out["single_mcap"])
    out["single_db3"] = single / "run.db3"
    shutil.copy(out["sqlite3"] / "sqlite3.db3", out["single_db3"])
    out["single_mcap_zstd"] = single / "run2.mcap.zstd"
    shutil.copy(out["mcap_file_zstd"] / "mcap_file_zstd.mcap.zstd", out["single_mcap_zstd"])
    nometa = base / "nometa"
    nometa.mkdir()
    shutil.copy(out["sqlite3"] / "sqlite3.db3", nometa / "data_0.db3")
    out["dir_without_metadata"] = nometa
    return out


# ----------------------------------------------------------------- reading


def test_sample_bag_is_small_and_complete():
    size = sum(p.stat().st_size for p in SAMPLE.iterdir())
    assert size < 200 * 1024, f"sample bag is {size} bytes"
    with BagReader(SAMPLE) as bag:
        assert bag.version == 9 and bag.storage == "mcap"
        assert {n: t.count for n, t in bag.topics.items()} == COUNTS
        assert all(t.decodable for t in bag.topics.values())
        assert bag.notes == []


@pytest.mark.parametrize("name", [
    "sqlite3", "mcap_plain", "mcap_file_zstd", "mcap_message_zstd", "sqlite3_file_zstd",
    "sqlite3_message_zstd", "single_mcap", "single_db3", "single_mcap_zstd",
    "dir_without_metadata"])
def test_every_form_reads_the_same_messages(variants, sample_messages, name):
    path = variants[name]
    before = tree_state(path)
    assert read_all(path) == sample_messages
    with BagReader(path) as bag:
        assert {n: t.count for n, t in bag.topics.items()} == COUNTS
        expected_storage = "sqlite3" if "sqlite3" in name or "db3" in name \
            or name == "dir_without_metadata" else "mcap"
        assert bag.storage == expected_storage
        if name.endswith("message_zstd"):
            assert bag.compression == "message"
        if name == "dir_without_metadata":
            assert any("no metadata.yaml" in n for n in bag.notes)
    assert tree_state(path) == before, "reading changed the bag"


def test_compressed_forms_are_really_compressed(variants):
    with open(variants["mcap_file_zstd"] / "mcap_file_zstd.mcap.zstd", "rb") as fh:
        assert fh.read(4) == b"\x28\xb5\x2f\xfd"  # zstd frame magic
    meta = (variants["sqlite3_message_zstd"] / "metadata.yaml").read_text()
    assert "compression_mode: message" in meta and "compression_format: zstd" in meta
    # the sample itself: zstd-compressed MCAP chunks (storage preset zstd_fast)
    data = (SAMPLE / "sample_bag.mcap").read_bytes()
    assert b"zstd" in data[:4096] or data.count(b"zstd") > 0


def test_decoding_and_fields():
    with BagReader(SAMPLE) as bag:
        decode = bag.decoder("/controller_state")
        _, _, raw = next(iter(bag.messages(["/controller_state"])))
        msg = decode(raw)
        assert msg.cycle == 0 and msg.enabled is True and msg.mode == "variable"
        store = bag.store_for("/controller_state")
        fields = dict(numeric_fields(store, "msg_defs/msg/ControllerState"))
        assert fields["reference"] == "float64" and fields["cycle"] == "uint64"
        assert "header.stamp.sec" not in fields  # stamps are not signals
        spec, get = resolve_field(store, FieldSpec("/controller_state", "feedback"),
                                  "msg_defs/msg/ControllerState")
        assert get(msg) == msg.feedback
        # default field of single-value types
        for topic, field in (("/setpoint", "data"), ("/displacement", "value")):
            t = bag.topics[topic]
            spec, _ = resolve_field(bag.store_for(topic), FieldSpec(topic), t.msgtype)
            assert spec.field == field


@pytest.mark.parametrize("field, words", [
    ("mode", "is a string, not a number"),
    ("enabled", "is a bool, not a number"),
    ("header", "is a message (std_msgs/msg/Header), not a number"),
    ("nothing", "has no field 'nothing'"),
    ("reference.x", "it has no field 'x'"),
])
def test_non_numeric_fields_are_refused(field, words):
    store = make_typestore()
    with pytest.raises(BagError, match=words.replace("(", r"\(").replace(")", r"\)")):
        resolve_field(store, FieldSpec("/controller_state", field),
                      "msg_defs/msg/ControllerState")


def test_parse_spec():
    assert parse_spec("/controller_state.reference") == FieldSpec("/controller_state",
                                                                  "reference")
    assert parse_spec("displacement") == FieldSpec("/displacement", "")
    assert parse_spec("/a/b.header.stamp.sec") == FieldSpec("/a/b", "header.stamp.sec")
    for bad in ("", "/x.", ".field", "/x..y", "a b"):
        with pytest.raises(BagError, match="bad topic spec"):
            parse_spec(bad)


# ----------------------------------------------------------------- writing


def _rosbag2_decode_metadata(info: dict) -> None:
    """Decode ``metadata.yaml`` as rosbag2_storage's yaml.hpp (jazzy) does.

    Asserts the keys each version requires and their types; QoS v9 enums
    must be rmw's string names.
    """
    v = info["version"]
    assert isinstance(v, int) and 1 <= v <= 9
    assert isinstance(info["storage_identifier"], str)
    assert isinstance(info["duration"]["nanoseconds"], int)
    assert isinstance(info["starting_time"]["nanoseconds_since_epoch"], int)
    assert isinstance(info["message_count"], int)
    rmw = {"history": {"system_default", "keep_last", "keep_all", "unknown"},
           "reliability": {"system_default", "reliable", "best_effort", "unknown",
                           "best_available"},
           "durability": {"system_default", "transient_local", "volatile", "unknown",
                          "best_available"},
           "liveliness": {"system_default", "automatic", "manual_by_topic", "unknown",
                          "best_available"}}
    for item in info["topics_with_message_count"]:
        tm = item["topic_metadata"]
        for key in ("name", "type", "serialization_format"):
            assert isinstance(tm[key], str)
        assert isinstance(item["message_count"], int)
        if v >= 9:
            qos = tm["offered_qos_profiles"]
            assert isinstance(qos, list)  # a sequence node, not a string
            for q in qos:
                for key, names in rmw.items():
                    assert q[key] in names, (key, q[key])
                assert isinstance(q["depth"], int)
                for key in ("deadline", "lifespan", "liveliness_lease_duration"):
                    assert isinstance(q[key]["sec"], int) and isinstance(q[key]["nsec"], int)
                assert isinstance(q["avoid_ros_namespace_conventions"], bool)
        elif v >= 4:
            assert isinstance(tm["offered_qos_profiles"], str)
        if v >= 7:
            assert isinstance(tm["type_description_hash"], str)
    assert all(isinstance(p, str) for p in info["relative_file_paths"])
    if v >= 3:
        assert isinstance(info["compression_format"], str)
        assert isinstance(info["compression_mode"], str)
    if v >= 5:
        for f in info["files"]:
            assert isinstance(f["path"], str) and isinstance(f["message_count"], int)
            assert isinstance(f["starting_time"]["nanoseconds_since_epoch"], int)
            assert isinstance(f["duration"]["nanoseconds"], int)
    if v >= 6:
        assert info["custom_data"] is None or isinstance(info["custom_data"], dict)
    if v >= 8:
        assert isinstance(info["ros_distro"], str)


def _yaml(path: Path) -> dict:
    from ruamel.yaml import YAML

    return YAML(typ="safe").load(path.read_text())["rosbag2_bagfile_information"]


@pytest.mark.parametrize("name", ["sqlite3", "mcap_plain", "mcap_file_zstd",
                                  "sqlite3_message_zstd"])
def test_written_metadata_is_jazzy_version_9(variants, name):
    meta = variants[name] / "metadata.yaml"
    info = _yaml(meta)
    _rosbag2_decode_metadata(info)
    assert info["version"] == 9 and info["ros_distro"] == (os.environ.get("ROS_DISTRO")
                                                            or "jazzy")
    assert info["storage_identifier"] == ("sqlite3" if "sqlite3" in name else "mcap")
    topics = {t["topic_metadata"]["name"]: t for t in info["topics_with_message_count"]}
    assert {n: t["message_count"] for n, t in topics.items()} == COUNTS
    assert info["message_count"] == sum(COUNTS.values())
    # the layout is the one rosbag2 writes, key for key, and our emitter round-trips
    text = meta.read_text()
    assert text == jazzy_metadata_yaml(info)
    order = [line.split(":")[0].strip() for line in text.splitlines()
             if line.startswith("  ") and not line.startswith("   ")]
    assert order == ["version", "storage_identifier", "duration", "starting_time",
                     "message_count", "topics_with_message_count", "compression_format",
                     "compression_mode", "relative_file_paths", "files", "custom_data",
                     "ros_distro"]


def _installed_type_hashes() -> dict:
    out = {}
    for f in (Path(sys.prefix) / "share" / "msg_defs" / "msg").glob("*.json"):
        doc = json.loads(f.read_text())
        for h in doc["type_hashes"]:
            out[h["type_name"]] = h["hash_string"]
    return out


def test_type_hashes_equal_rosidl_and_definitions_are_stored(variants):
    rosidl = _installed_type_hashes()
    if not rosidl:
        pytest.skip("msg_defs type description .json files are not installed in this venv")
    info = _yaml(variants["mcap_plain"] / "metadata.yaml")
    for t in info["topics_with_message_count"]:
        tm = t["topic_metadata"]
        if tm["type"].startswith("msg_defs/"):
            assert tm["type_description_hash"] == rosidl[tm["type"]]
    # std_msgs/Float64: the value rclpy's publishers report (checked live in
    # test_bag_ros.py); here: stable RIHS01 format
    assert all(t["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
               for t in info["topics_with_message_count"])
    with BagReader(variants["mcap_plain"] / "mcap_plain.mcap") as bag:
        for t in bag.topics.values():
            assert t.msgdef is not None and t.msgdef.data
            assert t.type_hash == rosidl.get(t.msgtype, t.type_hash)
        state = bag.topics["/controller_state"].msgdef.data
        assert "MSG: std_msgs/Header" in state and "float64 reference" in state


def _mcap_channel_metadata(path: Path) -> dict[str, dict[str, str]]:
    """Channel records (op 0x04) of an MCAP summary: topic -> metadata map."""
    data = path.read_bytes()
    out = {}
    pos = 8
    while pos < len(data) - 8:
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        body = data[pos + 9:pos + 9 + length]
        if op == 0x04:
            q = 4  # channel id u16, schema id u16
            (n,) = struct.unpack_from("<I", body, q)
            topic = body[q + 4:q + 4 + n].decode()
            q += 4 + n
            (n,) = struct.unpack_from("<I", body, q)
            q += 4 + n  # message encoding
            (n,) = struct.unpack_from("<I", body, q)
            end = q + 4 + n
            q += 4
            meta = {}
            while q < end:
                (kn,) = struct.unpack_from("<I", body, q)
                key = body[q + 4:q + 4 + kn].decode()
                q += 4 + kn
                (vn,) = struct.unpack_from("<I", body, q)
                meta[key] = body[q + 4:q + 4 + vn].decode()
                q += 4 + vn
            out[topic] = meta
        pos += 9 + length
        if op == 0x02:  # footer
            break
    return out


def test_mcap_channels_carry_qos_and_type_hash(variants):
    from ruamel.yaml import YAML

    channels = _mcap_channel_metadata(variants["mcap_plain"] / "mcap_plain.mcap")
    assert set(channels) == set(COUNTS)
    for topic, meta in channels.items():
        assert set(meta) == {"offered_qos_profiles", "topic_type_hash"}
        assert meta["topic_type_hash"].startswith("RIHS01_")
        qos = YAML(typ="safe").load(meta["offered_qos_profiles"])
        assert isinstance(qos, list) and qos[0]["reliability"] in ("reliable", "best_effort")
    assert YAML(typ="safe").load(channels["/displacement"]["offered_qos_profiles"])[0][
        "reliability"] == "best_effort"


def test_writer_refuses_existing_path_and_bad_options(tmp_path):
    with pytest.raises(BagError, match="already exists"):
        BagWriter(SAMPLE)
    with pytest.raises(BagError, match="storage 'rosbag1' not supported"):
        BagWriter(tmp_path / "x", "rosbag1")
    with pytest.raises(BagError, match="applies to mcap only"):
        BagWriter(tmp_path / "y", "sqlite3", storage_preset="zstd_fast")
    with pytest.raises(BagError, match="no such directory"):
        BagWriter(tmp_path / "missing" / "bag")


def test_unknown_type_is_stored_without_definition_and_skipped_with_a_note(tmp_path):
    src = tmp_path / "mixed"
    with BagReader(SAMPLE) as bag:
        with BagWriter(src, "mcap") as w:
            t = bag.topics["/controller_state"]
            w.add_topic("/controller_state", t.msgtype, t.offered_qos, t.type_hash)
            note = w.add_topic("/vendor", "vendor_msgs/msg/Secret", (),
                               "RIHS01_" + "ab" * 32)
            assert "no definition of vendor_msgs/msg/Secret" in note
            for topic, ts, data in bag.messages(["/controller_state"]):
                w.write(topic, ts, data)
            w.write("/vendor", bag.start_ns, b"\x00\x01\x00\x00\x07\x00\x00\x00")
    with BagReader(src) as bag:
        v = bag.topics["/vendor"]
        assert not v.decodable and "unknown message type vendor_msgs/msg/Secret" in v.note
        assert any(n.startswith("skipping /vendor") for n in bag.notes)
        assert bag.topics["/controller_state"].decodable
        with pytest.raises(BagError, match="cannot decode /vendor"):
            bag.decoder("/vendor")


# ----------------------------------------------------------- real rosbag2 bags


def _real_bag(name: str) -> Path:
    path = REAL_BAGS / name
    assert path.exists(), f"{path} is missing from the repository"
    return path


@pytest.mark.parametrize("name, storage, version", [
    ("talker_mcap", "mcap", 4), ("talker_sqlite3", "sqlite3", 4),
    ("talker_mcap/talker.mcap", "mcap", None), ("talker_sqlite3/talker.db3", "sqlite3", None),
])
def test_real_talker_bags_read(name, storage, version):
    path = _real_bag(name)
    before = tree_state(path)
    with BagReader(path) as bag:
        assert bag.storage == storage and bag.version == version
        assert {n: t.count for n, t in bag.topics.items()} == {
            "/topic": 10, "/rosout": 10, "/parameter_events": 0}
        # the rosbags 0.11.9 quirk (directory yields nothing) does not affect us
        msgs = list(bag.messages())
        assert len(msgs) == 20
        # talker.db3 stores bogus definitions (Log as 'uint8 level'): the
        # built-in Jazzy types decode it
        decode = bag.decoder("/rosout")
        logs = [decode(d) for t, _, d in msgs if t == "/rosout"]
        assert all(isinstance(m.msg, str) and m.name for m in logs)
        strings = [bag.decoder("/topic")(d).data for t, _, d in msgs if t == "/topic"]
        assert strings == [f"Hello, world! {i}" for i in range(10)]
        _rosbag2_decode_metadata({**_yaml(path / "metadata.yaml"), "files": [],
                                  "custom_data": None}) if version else None
    assert tree_state(path) == before


@pytest.mark.parametrize("name", ["cdr_test_mcap", "cdr_test_mcap/cdr_test_0.mcap"])
def test_real_bag_with_types_known_only_from_stored_definitions(name):
    path = _real_bag(name)
    with BagReader(path) as bag:
        assert {n: t.count for n, t in bag.topics.items()} == {"/array_topic": 4,
                                                                "/test_topic": 3}
        for t in bag.topics.values():
            assert t.decodable and t.note == "decoded with the definition stored in the bag"
        decode = bag.decoder("/test_topic")
        values = [decode(d) for _, _, d in bag.messages(["/test_topic"])]
        assert len(values) == 3 and all(isinstance(v.float64_value, float) for v in values)
        fields = dict(numeric_fields(bag.store_for("/test_topic"), "test_msgs/msg/BasicTypes",
                                     floats_only=True))
        assert set(fields) == {"float32_value", "float64_value"}


# ----------------------------------------------------------------- bad input


def _truncate(src: Path, dst: Path, keep: float) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * keep)])
    return dst


def _zero_middle(src: Path, dst: Path) -> Path:
    data = bytearray(src.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 4096] = bytes(4096)
    dst.write_bytes(bytes(data))
    return dst


@pytest.fixture
def broken(tmp_path, variants):
    """Factory of broken bags: name -> (path, expected words)."""
    mcap = SAMPLE / "sample_bag.mcap"
    db3 = variants["sqlite3"] / "sqlite3.db3"

    def make(name: str):
        if name == "missing":
            return tmp_path / "nope", "no such file or directory"
        if name == "not_a_bag_dir":
            d = tmp_path / "plain_dir"
            d.mkdir()
            (d / "notes.txt").write_text("hello")
            return d, "not a rosbag2 bag (no metadata.yaml and no .mcap or .db3 file)"
        if name == "not_a_bag_file":
            f = tmp_path / "readme.txt"
            f.write_text("hello")
            return f, "not a rosbag2 bag"
        if name == "empty_mcap":
            f = tmp_path / "empty.mcap"
            f.write_bytes(b"")
            return f, "empty"
        if name == "garbage_mcap":
            f = tmp_path / "garbage.mcap"
            f.write_bytes(os.urandom(5000))
            return f, "not an MCAP file"
        if name == "truncated_mcap":
            return _truncate(mcap, tmp_path / "trunc.mcap", 0.6), "corrupt or truncated mcap"
        if name == "corrupt_mcap":
            return _zero_middle(mcap, tmp_path / "corrupt.mcap"), "corrupt"
        if name == "truncated_mcap_in_dir":
            d = tmp_path / "bagdir"
            shutil.copytree(SAMPLE, d)
            _truncate(SAMPLE / "sample_bag.mcap", d / "sample_bag.mcap", 0.5)
            return d, "corrupt or truncated mcap"
        if name == "garbage_db3":
            f = tmp_path / "garbage.db3"
            f.write_bytes(os.urandom(8192))
            return f, "not an sqlite3 database"
        if name == "truncated_db3":
            return _truncate(db3, tmp_path / "trunc.db3", 0.5), "corrupt"
        if name == "corrupt_db3":
            return _zero_middle(db3, tmp_path / "corrupt.db3"), "corrupt"
        if name == "corrupt_zstd":
            f = tmp_path / "bad.mcap.zstd"
            data = bytearray((variants["mcap_file_zstd"] / "mcap_file_zstd.mcap.zstd")
                             .read_bytes())
            f.write_bytes(bytes(data[: len(data) // 2]))
            return f, "zstd"
        if name == "corrupt_metadata":
            d = tmp_path / "badmeta"
            shutil.copytree(SAMPLE, d)
            (d / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
            return d, "corrupt YAML"
        if name == "metadata_not_rosbag2":
            d = tmp_path / "othermeta"
            shutil.copytree(SAMPLE, d)
            (d / "metadata.yaml").write_text("something: else\n")
            return d, "not rosbag2 metadata"
        if name == "listed_file_missing":
            d = tmp_path / "nofile"
            shutil.copytree(SAMPLE, d)
            (d / "sample_bag.mcap").unlink()
            return d, "lists 'sample_bag.mcap', which is missing"
        raise AssertionError(name)

    return make


BROKEN = ["missing", "not_a_bag_dir", "not_a_bag_file", "empty_mcap", "garbage_mcap",
          "truncated_mcap", "corrupt_mcap", "truncated_mcap_in_dir", "garbage_db3",
          "truncated_db3", "corrupt_db3", "corrupt_zstd", "corrupt_metadata", "metadata_not_rosbag2",
          "listed_file_missing"]


@pytest.mark.parametrize("name", BROKEN)
def test_bad_bags_raise_one_line_bag_error(broken, name):
    path, words = broken(name)
    before = tree_state(path) if path.exists() else None
    with pytest.raises(BagError) as info:
        with BagReader(path) as bag:  # some damage shows only when reading the data
            for _topic, _ts, _data in bag.messages():
                pass
    text = str(info.value)
    assert "\n" not in text and words in text, text
    assert str(path) in text or path.name in text, text
    if before is not None:
        assert tree_state(path) == before
