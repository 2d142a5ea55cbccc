"""``phaser-ros identify --channel``: the channels of a multi_actuator, one multi_controller file.

Over DDS: a two-channel ``multi_actuator`` at 250 Hz whose channels are
different plants (``y``: gain 1.3, its own Preisach weights) is identified
with ``--channel all`` in a child process, as a user runs it; while one
channel is excited the other stays at its safe command; each channel's lags
are the offline identification's of the same plant; the designs differ; the
written file is accepted by a ``multi_controller``, each channel with its
design. Offline: the parameter document and its YAML (channel names quoted).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from phaser_ros.apps import identify_channels as IC
from phaser_ros.core import actuator_id as A
from phaser_ros.core.design import ControllerConfig

import conftest

#: the reduced plan of tests/test_identify.py's piezo runs at 250 Hz
PLAN = ["--rate-hz", "250", "--amplitudes", "0.5", "2.0", "3.5", "--frequencies", "1", "2", "4",
        "--band-hz", "0.1", "10", "--margin-amplitudes", "2.0", "5.0", "--margin-frequencies",
        "20", "40", "60", "80", "100", "120"]
#: as tests/test_identify.py: a loaded shared machine holds and loses samples
LOADED = ["--max-drop-percent", "30", "--max-phase-std-deg", "1.0"]
PLANTS = {"x": {"gain": 1.0, "weights_seed": -1, "safe_command": 0.0},
          "y": {"gain": 1.3, "weights_seed": 1, "safe_command": 0.25}}


def test_multi_controller_document_updates_an_existing_one_and_quotes_channel_names(tmp_path):
    base = {"multi_controller": {"ros__parameters": {
        "channels": ["x", "y"], "rate_hz": 250.0, "feedback_wait_us": 300,
        "x": {"mode": "fixed", "angle_deg": 3.0}}},
        "multi_actuator": {"ros__parameters": {"channels": ["x", "y"]}}}
    cfg = ControllerConfig(rate_hz=250.0, mode="gain_only", loop_gain=2.5)
    doc = IC.multi_controller_params(["x", "y"], 250.0, {"y": cfg}, base)
    sec = doc["multi_controller"]["ros__parameters"]
    assert sec["x"] == {"mode": "fixed", "angle_deg": 3.0}  # kept
    assert sec["y"]["mode"] == "gain_only" and sec["y"]["loop_gain"] == 2.5
    assert "rate_hz" not in sec["y"] and sec["rate_hz"] == 250.0 and sec["feedback_wait_us"] == 300
    assert base["multi_controller"]["ros__parameters"].get("y") is None  # not modified
    path = tmp_path / "multi.yaml"
    IC.write_multi_controller_yaml(str(path), doc, header="# test\n")
    text = path.read_text()
    assert '"y":' in text and text.count('- "y"') == 2, text  # both channel lists
    back = yaml.safe_load(text)
    assert back["multi_controller"]["ros__parameters"]["y"]["loop_gain"] == 2.5
    assert back["multi_actuator"] == base["multi_actuator"]


def test_channel_refuses_a_bag_or_offline_source(capsys):
    from phaser_ros.apps import identify as I

    assert I.main(["--offline", "piezo", "--channel", "x"]) == 2
    assert "--from-bag DIR/<channel>" in capsys.readouterr().err


@pytest.mark.parametrize("text, says", [("a: [1, 2\n", "while parsing"),
                                         ("- just a list\n", "not a ROS 2 parameter file")])
def test_an_unreadable_out_file_is_refused_before_any_ros_work(tmp_path, capsys, text, says):
    from phaser_ros.apps import identify as I

    out = tmp_path / "multi.yaml"
    out.write_text(text)
    assert I.main(["--channel", "all", "--out", str(out), "--discovery-timeout-s", "2"]) == 2
    err = capsys.readouterr().err
    assert f"--out {out}" in err and says in err, err
    assert out.read_text() == text  # left as it was


def test_no_multi_actuator_is_a_clear_error(capsys):
    from phaser_ros.apps import identify as I

    assert I.main(["--channel", "all", "--actuator-node", "nobody_here",
                   "--discovery-timeout-s", "2"]) == 2
    err = capsys.readouterr().err
    assert "no multi-channel actuator" in err and "/nobody_here/get_parameters" in err


def _actuator_params(tmp_path) -> str:
    lines = ["multi_actuator:", "  ros__parameters:", '    channels: ["x", "y"]',
             "    rate_hz: 250.0", "    command_timeout_s: 30.0"]
    for ch, p in PLANTS.items():
        lines += [f'    "{ch}":', "      preset: piezo"] + [f"      {k}: {v}"
                                                           for k, v in p.items()]
    path = tmp_path / "actuator.yaml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _offline_lags(name: str) -> np.ndarray:
    from phaser_ros.apps import identify as I
    from phaser_ros.core.transducer import make_transducer

    args = I._parser().parse_args(["--offline", "piezo", *PLAN])
    plan = I._build_plan(args, "piezo", None)
    p = PLANTS[name]
    plant = make_transducer("piezo", fs_hz=250.0, gain=p["gain"],
                            weights_seed=None if p["weights_seed"] < 0 else p["weights_seed"])
    ident = A.analyse(A.simulate_plan(plant, plan), plan)
    return np.asarray(A.check(ident, nominal_amplitude=2.0)["lag_deg"])


@pytest.mark.timeout(900)
def test_ros_identify_every_channel_in_turn_into_one_multi_controller_file(spawn_node, tmp_path):
    from msg_defs.msg import ChannelValues
    from phaser_ros.ros.qos import CONTROL_QOS
    from phaser_ros.ros.testing import RosProbe

    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2000,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)
    assert CONTROL_QOS.reliability == ReliabilityPolicy.BEST_EFFORT
    act = spawn_node("multi_actuator", "--params-file", _actuator_params(tmp_path))
    out = tmp_path / "multi.yaml"
    with RosProbe("test_identify_channels_probe") as probe:
        applied = probe.record(ChannelValues, "command_applied", deep,
                               transform=lambda m: tuple(m.values))
        probe.wait_for(lambda: len(applied) > 20, 60.0, "the multi_actuator's command_applied")
        cmd = [sys.executable, "-m", "phaser_ros.cli", "identify", "--channel", "all",
               *PLAN, *LOADED, "--out", str(out), "--no-progress"]
        for attempt in range(3):  # a loaded machine's refusal is rerun (tests/test_identify.py)
            proc = subprocess.Popen(cmd, env=conftest.ros_env(), cwd=str(conftest.REPO),
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            t_end = time.monotonic() + 800
            while proc.poll() is None and time.monotonic() < t_end:
                probe.spin_for(0.2)
            if proc.poll() is None:
                proc.kill()
            output = proc.communicate()[0]
            print(output[-6000:])
            if proc.returncode == 0 or not (proc.returncode == 1 and "refused" in output):
                break
        assert proc.returncode == 0, output[-4000:]
        assert act.alive()
    # while one channel was excited the other stayed at its safe command
    values = np.array(list(applied.items))
    safe = np.array([PLANTS[c]["safe_command"] for c in ("x", "y")])
    at_rest = np.isclose(values, safe)
    assert values.shape[0] > 1000 and np.all(at_rest.any(axis=1)), values[~at_rest.any(axis=1)]
    assert (~at_rest[:, 0]).sum() > 500 and (~at_rest[:, 1]).sum() > 500  # both excited
    # each channel: its own plant's lags, a design of its own
    doc = yaml.safe_load(out.read_text())
    sec = doc["multi_controller"]["ros__parameters"]
    assert sec["channels"] == ["x", "y"] and sec["rate_hz"] == 250.0
    for ch in ("x", "y"):
        data = json.loads(out.with_suffix(f".{ch}.identification.json").read_text())
        np.testing.assert_allclose(data["checks"]["lag_deg"], _offline_lags(ch), atol=0.5)
        assert "rate_hz" not in sec[ch] and sec[ch]["mode"] == data["config"]["mode"]
        if sec[ch]["mode"].startswith("inverse_preisach"):
            assert sec[ch]["model_file"] == str(out.with_suffix(f".{ch}.identification.json"))
    # the 1.3x plant: a loop gain about 1.3x lower
    ratio = sec["x"]["loop_gain"] / sec["y"]["loop_gain"]
    assert 1.1 < ratio < 1.5, (sec["x"]["loop_gain"], sec["y"]["loop_gain"])
    # the multi_controller takes the file: each channel its design
    spawn_node("multi_controller", "--params-file", str(out))
    with RosProbe("test_identify_channels_params") as probe:
        from rcl_interfaces.srv import GetParameters

        probe.client.wait_for_service(GetParameters, "/multi_controller/get_parameters", 60.0)
        got = probe.client.get_parameters("/multi_controller",
                                          ["x.loop_gain", "y.loop_gain", "y.mode", "rate_hz"])
        # configured and active: every channel's design built, its model file read
        from lifecycle_msgs.srv import GetState

        def state() -> str:
            return probe.client.call(GetState, "/multi_controller/get_state",
                                     GetState.Request(), 30.0).current_state.label

        probe.wait_for(lambda: state() == "active", 120.0, "the multi_controller active")
    assert got["x.loop_gain"] == pytest.approx(sec["x"]["loop_gain"])
    assert got["y.loop_gain"] == pytest.approx(sec["y"]["loop_gain"])
    assert got["y.mode"] == sec["y"]["mode"] and got["rate_hz"] == 250.0
