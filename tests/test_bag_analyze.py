"""Offline analysis of bags (``phaser-ros analyze``), without ROS.

Properties checked
------------------
* The per-loop L and M of a bag equal what the monitor's
  ``LoopMeasureAccumulator`` (same dead band, points, sample rate) gives on
  the same samples, to 1e-9 relative, and the monitor's recorded
  ``hysteresis_metrics`` are all reproduced; the defaults are the monitor
  node's parameter defaults.
* ``--json`` holds ``loops`` [{index, L, M}, ...] and ``summary`` {L, M,
  M_normalized, lag_deg} (means over the loops); ``--plots`` writes PNGs.
* Both storages, a single file without metadata.yaml and compressed bags give
  the same numbers; pairs from two topics (``std_msgs/Float64`` input,
  ``StampedScalar`` output) follow the monitor's latest-input rule.
* Every bad input is one line on stderr, no traceback, exit status 2; unknown
  types elsewhere in the bag are a note, not an error; nothing is written into
  the bag read (outputs inside it are refused).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from phaser_ros.bag import analyze
from phaser_ros.bag.io import BagReader, BagWriter, convert_bag
from phaser_ros.core.measures import LoopMeasureAccumulator

from test_bag_io import SAMPLE, REAL_BAGS, tree_state  # noqa: I001 - sibling test module

RTOL = 1e-9


def run_cli(capsys, *args) -> tuple[int, str, str]:
    code = analyze.main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def _samples(path):
    with BagReader(path) as bag:
        decode = bag.decoder("/controller_state")
        states = [decode(d) for _, _, d in bag.messages(["/controller_state"])]
        dm = bag.decoder("/hysteresis_metrics")
        metrics = [dm(d) for _, _, d in bag.messages(["/hysteresis_metrics"])]
    return states, metrics


def test_defaults_are_the_monitor_nodes():
    pytest.importorskip("rclpy", reason="the monitor node needs ROS 2 (rclpy not installed)")
    from phaser_ros.nodes import monitor  # the project's own: a broken import fails the test

    spec = {p.name: p.default for p in monitor.PARAMETERS}
    for name, value in analyze.MONITOR_DEFAULTS.items():
        assert spec[name] == value, name
    assert analyze.DEFAULT_INPUT == f"/{spec['input_topic']}.{spec['input_field']}"
    assert analyze.DEFAULT_OUTPUT == f"/{spec['output_topic']}.{spec['output_field']}"


def test_loops_equal_the_monitor_accumulator(tmp_path, capsys):
    out_json = tmp_path / "a.json"
    code, out, err = run_cli(capsys, SAMPLE, "--json", out_json)
    assert code == 0, err
    doc = json.loads(out_json.read_text())
    states, metrics = _samples(SAMPLE)
    d = analyze.MONITOR_DEFAULTS
    acc = LoopMeasureAccumulator(d["sample_rate_hz"], dead_band=d["dead_band"],
                                 n_points=d["n_points"], max_loop_s=d["max_loop_s"])
    online = [r for s in states if (r := acc.push(s.reference, s.feedback)) is not None]
    assert len(online) == len(doc["loops"]) == len(metrics) == 4
    for r, loop, m in zip(online, doc["loops"], metrics):
        assert loop["index"] == r.index == m.loop_index
        for key, want in (("L", r.L), ("M", r.M)):
            assert math.isclose(loop[key], want, rel_tol=RTOL, abs_tol=0.0), key
        assert math.isclose(loop["L"], m.arc_length, rel_tol=RTOL)
        assert math.isclose(loop["M"], m.average_measure, rel_tol=RTOL)
        assert math.isclose(loop["lag_deg"], m.lag_deg, rel_tol=RTOL, abs_tol=1e-12)
    s = doc["summary"]
    assert set(s) >= {"L", "M", "M_normalized", "lag_deg"}
    assert math.isclose(s["L"], np.mean([r.L for r in online]), rel_tol=1e-12)
    assert math.isclose(s["M"], np.mean([r.M for r in online]), rel_tol=1e-12)
    assert math.isclose(s["M_normalized"], np.mean([r.M_normalized for r in online]),
                        rel_tol=1e-12)
    assert math.isclose(s["lag_deg"], np.mean([r.lag_deg for r in online]), rel_tol=1e-12)
    assert doc["monitor_check"]["matched"] == doc["monitor_check"]["published"] == 4
    assert "monitor check: 4/4 loops of /hysteresis_metrics reproduced" in out
    assert "input/output from /hysteresis_metrics" in err  # the pair came from the metrics


def test_same_numbers_from_every_storage_form(tmp_path, capsys):
    forms = {"sqlite3": tmp_path / "sq", "mcap_msg_zstd": tmp_path / "mz"}
    convert_bag(SAMPLE, forms["sqlite3"], "sqlite3")
    convert_bag(SAMPLE, forms["mcap_msg_zstd"], "mcap", compression_mode="message")
    single = tmp_path / "single"
    single.mkdir()
    shutil.copy(SAMPLE / "sample_bag.mcap", single / "x.mcap")
    shutil.copy(forms["sqlite3"] / "sq.db3", single / "x.db3")
    forms["single_mcap"] = single / "x.mcap"
    forms["single_db3"] = single / "x.db3"
    ref = analyze.analyze_bag(SAMPLE)
    for name, path in forms.items():
        res = analyze.analyze_bag(path)
        assert [(r.L, r.M) for r in res.loops] == [(r.L, r.M) for r in ref.loops], name
        assert res.monitor is not None and res.monitor.matched == 4, name


def test_two_topic_pair_and_default_fields(capsys):
    code, out, err = run_cli(capsys, SAMPLE, "--input", "/setpoint", "--output", "displacement",
                             "-q")
    assert code == 0, err
    assert "/setpoint.data -> /displacement.value" in out
    assert "paired with the latest /setpoint sample" in err
    res = analyze.analyze_bag(SAMPLE, "/setpoint", "/displacement")
    # in the sample each displacement arrives after its cycle's setpoint: same pairs
    ref = analyze.analyze_bag(SAMPLE)
    np.testing.assert_array_equal(res.u, ref.u)
    np.testing.assert_array_equal(res.y, ref.y)
    assert res.monitor is not None and res.monitor.published == 0


def test_other_parameters_change_the_loops(capsys):
    ref = analyze.analyze_bag(SAMPLE)
    coarse = analyze.analyze_bag(SAMPLE, n_points=10)
    assert len(coarse.loops) == len(ref.loops)
    assert coarse.loops[1].M != ref.loops[1].M and coarse.loops[1].L == ref.loops[1].L
    assert coarse.monitor.matched == 0  # the monitor used 100 points
    code, _, err = run_cli(capsys, SAMPLE, "--n-points", "1")
    assert code == 2 and "n_points must be an integer >= 2" in err


def test_plots_and_nothing_written_into_the_bag(tmp_path, capsys):
    before = tree_state(SAMPLE)
    code, out, err = run_cli(capsys, SAMPLE, "--plots", tmp_path / "plots", "--json",
                             tmp_path / "x.json", "-q")
    assert code == 0, err
    for name in ("loops.png", "measures.png", "signals.png"):
        p = tmp_path / "plots" / name
        assert p.stat().st_size > 5000 and p.read_bytes()[:4] == b"\x89PNG"
    assert tree_state(SAMPLE) == before


def test_outputs_inside_the_bag_are_refused(tmp_path, capsys):
    bag = tmp_path / "bag"
    shutil.copytree(SAMPLE, bag)
    before = tree_state(bag)
    for option, target in (("--json", bag / "a.json"), ("--plots", bag / "plots"),
                           ("--json", bag / "sample_bag.mcap")):
        code, _, err = run_cli(capsys, bag, option, target)
        assert code == 2 and "inside the bag" in err and err.count("\n") == 1
    assert tree_state(bag) == before


# --------------------------------------------------------------- bad input


def _unknown_type_bag(tmp_path: Path) -> Path:
    path = tmp_path / "with_vendor_topic"
    with BagReader(SAMPLE) as bag, BagWriter(path, "sqlite3") as w:
        for name in ("/controller_state", "/hysteresis_metrics"):
            t = bag.topics[name]
            w.add_topic(name, t.msgtype, t.offered_qos, t.type_hash)
        w.add_topic("/vendor", "vendor_msgs/msg/Secret", (), "RIHS01_" + "cd" * 32)
        for topic, ts, data in bag.messages(["/controller_state", "/hysteresis_metrics"]):
            w.write(topic, ts, data)
            if topic == "/hysteresis_metrics":
                w.write("/vendor", ts, b"\x00\x01\x00\x00\x01\x02\x03\x04")
    return path


def test_unknown_types_elsewhere_are_a_note(tmp_path, capsys):
    path = _unknown_type_bag(tmp_path)
    code, out, err = run_cli(capsys, path, "-q")
    assert code == 0, err
    assert "note: skipping /vendor: unknown message type vendor_msgs/msg/Secret" in err
    assert "4/4 loops" in out


def _bad_cases(tmp_path: Path) -> dict:
    trunc = tmp_path / "trunc.mcap"
    data = (SAMPLE / "sample_bag.mcap").read_bytes()
    trunc.write_bytes(data[: len(data) // 2])
    corrupt = tmp_path / "corrupt.mcap"
    bad = bytearray(data)
    bad[len(bad) // 3:len(bad) // 3 + 4096] = bytes(4096)
    corrupt.write_bytes(bytes(bad))
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "a.txt").write_text("x")
    return {
        "missing path": ([tmp_path / "nope"], "no such file or directory"),
        "not a bag": ([plain], "not a rosbag2 bag"),
        "truncated file": ([trunc], "corrupt or truncated mcap file"),
        "corrupt file": ([corrupt], "corrupt"),
        "absent topic": ([SAMPLE, "--input", "/nothing.value"], "no topic /nothing in the bag"),
        "absent output": ([SAMPLE, "--output", "/controller_state2"], "no topic /controller_state2"),
        "not numeric": ([SAMPLE, "--output", "/controller_state.mode"],
                        "is a string, not a number"),
        "not numeric (bool)": ([SAMPLE, "--input", "/controller_state.saturated"],
                               "is a bool, not a number"),
        "no such field": ([SAMPLE, "--input", "/controller_state.velocity"],
                          "has no field 'velocity'"),
        "unknown type asked": ([_unknown_type_bag(tmp_path), "--input", "/vendor"],
                               "cannot decode /vendor: unknown message type"),
        "several values": ([SAMPLE, "--input", "/controller_state", "--output",
                            "/controller_state.feedback"], "has no single numeric value"),
        "no loop": ([SAMPLE, "--input", "/controller_state.cycle"], "no closed loop"),
    }


CASES = ["missing path", "not a bag", "truncated file", "corrupt file", "absent topic",
         "absent output", "not numeric", "not numeric (bool)", "no such field",
         "unknown type asked", "several values", "no loop"]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, case):
    args, words = _bad_cases(tmp_path)[case]
    code, out, err = run_cli(capsys, *args)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("phaser-ros analyze: error: "), err
    assert words in lines[0], lines[0]
    assert "Traceback" not in err


def test_bad_input_through_the_command_line(tmp_path):
    """The real console path: ``phaser-ros analyze`` in a child process."""
    proc = subprocess.run([sys.executable, "-m", "phaser_ros.cli", "analyze",
                           str(tmp_path / "missing_bag")], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "no such file or directory" in proc.stderr


# ------------------------------------------------------- real rosbag2 bags


def _real_bag(name: str) -> Path:
    path = REAL_BAGS / name
    assert path.exists(), f"{path} is missing from the repository"
    return path


@pytest.mark.parametrize("name", ["talker_mcap", "talker_sqlite3", "talker_mcap/talker.mcap",
                                  "talker_sqlite3/talker.db3"])
def test_real_bags_without_numeric_topic_say_so(capsys, name):
    path = _real_bag(name)
    before = tree_state(path)
    code, out, err = run_cli(capsys, path)
    assert code == 2 and err.count("\n") == 1
    assert "holds no usable numeric topic" in err
    assert "/topic (std_msgs/msg/String, 10)" in err
    assert tree_state(path) == before


def test_real_bag_with_numeric_fields_lists_them(capsys):
    path = _real_bag("cdr_test_mcap")
    code, _, err = run_cli(capsys, path)
    assert code == 2 and "no topic /controller_state" in err
    assert "/test_topic.float32_value, /test_topic.float64_value" in err
    # a pair of its fields reads (3 messages: no loop, said clearly)
    code, _, err = run_cli(capsys, path, "--input", "/test_topic.float64_value", "--output",
                           "/test_topic.float32_value")
    assert code == 2 and "no closed loop" in err and "in 3 samples" in err
