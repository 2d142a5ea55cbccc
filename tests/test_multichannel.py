"""Multi-channel nodes (issue 22, stage 1): one actuator and one controller node for N channels.

Properties checked
------------------
Offline (no DDS):

* the ``ChannelValues`` CDR bytes the nodes write and read are rclpy's own
  (``serialize_message`` / ``deserialize_message``), whatever the frame_id;
* the multi-channel stepping (:class:`phaser_ros.core.multichannel.ChannelLoops`)
  gives, per channel, the commands of the single-channel controller for the
  same inputs to 1e-12: a displacement sequence recorded from three
  different closed loops (three plants, three designs) is replayed through
  the stepping code and through each channel's own single-channel
  ``LoopSupervisor`` + ``PhaserController`` and bare ``PhaserController``;
* the simulated plants of the channels differ: ``gain`` scales the preset's
  output exactly, ``weights_seed`` changes the hysteresis (the same seed the
  same plant);
* channel names are validated (duplicates, non-tokens, empty list).

Over DDS (real nodes in child processes, loopback; no timed assertions --
every wait is "until, at most"):

* three channels with different plants (piezo gain 1 / 1.3 / 0.8, varied
  Preisach weights) and different designs (variable, fixed, gain_only) close
  the loop through one ``multi_actuator`` and one ``multi_controller``, and
  each channel settles on its own setpoint, by ``<channel>/setpoint`` and by
  ``setpoint_stamped``;
* a NaN on one channel (stamped setpoint, per-channel setpoint, command to
  the actuator) is refused and counted for that channel only; the other
  channels take their new setpoints and track them;
* messages of the wrong length (``command``, ``setpoint_stamped``) are
  refused and counted, and the nodes go on closing the loops;
* per channel, live: a supervisory parameter (``y.safe_command``) is in force
  at once; a design change (``x.mode``, ``x.loop_gain``) is designed in the
  worker and swapped in for x alone, the loops still tracking; crossed band
  edges and a safe command beyond ``command_max`` are refused with the
  reason, ``channels`` is read-only;
* a stale sensor on one channel (NaN values): that channel holds, then
  commands its own safe command; the others close their loops;
* contradicting read-only channel parameters end the node at start (exit 2);
* lifecycle: an unconfigured actuator publishes nothing; configured
  (inactive) every channel is at its own safe command; active it applies
  the controller's commands; deactivated every ``command_applied`` after the
  reply is each channel's safe command; a deactivated controller's
  ``command`` falls silent and resumes on activate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import conftest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from lifecycle_msgs.msg import Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions, GetState  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from msg_defs.msg import ChannelValues  # noqa: E402
from phaser_ros.core.design import ControllerConfig, make_controller  # noqa: E402
from phaser_ros.core.multichannel import ChannelLoops, check_length, design_channels  # noqa: E402
from phaser_ros.core.supervisor import LoopSupervisor  # noqa: E402
from phaser_ros.core.transducer import make_transducer  # noqa: E402
from phaser_ros.ros import defaults  # noqa: E402
from phaser_ros.ros.channels import (check_channel_names, pack_channel_values,  # noqa: E402
                                     read_channel_values)
from phaser_ros.ros.qos import CONTROL_QOS, SETPOINT_QOS, SETPOINT_STREAM_QOS  # noqa: E402
from phaser_ros.ros.stamps import stamp_to_ns  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

START_S = 90.0  # node start-up under load (imports, discovery, three designs)
TOL = 0.06  # settled: |y - r| below this (output units), as test_nodes_loop
CHANNELS = ("x", "y", "z")
PLANTS = {"x": dict(gain=1.0, weights_seed=-1), "y": dict(gain=1.3, weights_seed=1),
          "z": dict(gain=0.8, weights_seed=2)}
MODES = {"x": {}, "y": {"mode": "fixed", "angle_deg": 3.0},
         "z": {"mode": "gain_only", "loop_gain": 10.0}}
#: the actuator's safe commands: far from every command the loops settle at for the test's
#: setpoints (|u| < 1.5), so "applying the controller's commands" is told from "safe"
SAFE = {"x": -2.0, "y": 2.5, "z": -3.0}


def _config(**changes) -> ControllerConfig:
    base = ControllerConfig.from_ros_params(dict(defaults.CONTROLLER))
    return base.replace(**changes) if changes else base


# ------------------------------------------------------------------ offline
@pytest.mark.parametrize("frame_id", ["", "ab", "abcdefg"])
@pytest.mark.parametrize("values", [[1.5], [1.0, -2.0, 3.25], list(np.linspace(-1, 1, 16))])
def test_channel_values_bytes_are_rclpys(frame_id, values):
    msg = ChannelValues()
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345678
    msg.header.frame_id = frame_id
    msg.values = values
    sec, nsec, back = read_channel_values(serialize_message(msg))
    assert (sec, nsec, list(back)) == (12, 345678, values)
    if frame_id == "":
        assert deserialize_message(pack_channel_values(12, 345678, values), ChannelValues) == msg


def test_truncated_channel_values_bytes_are_refused():
    data = pack_channel_values(1, 2, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="beyond"):
        read_channel_values(data[:-8])
    with pytest.raises(ValueError, match="not a little-endian CDR"):
        read_channel_values(b"\x00\x00" + data[2:])


def _closed_loop_record(config, plant, r_seq, safe=0.0):
    """Run one channel's single-channel loop (LoopSupervisor + its controller) on ``plant``:
    the displacement it saw and the commands it sent."""
    sup = LoopSupervisor(make_controller(config), safe_command=safe,
                         displacement_timeout_s=0.05, t_start=0.0)
    y = plant.reset(safe)
    ys, us = [], []
    for k, r in enumerate(r_seq):
        t = (k + 1) * 1e-3
        u = sup.cycle(t, r, 0.0, y, t)
        ys.append(y)
        us.append(u)
        y = plant.step(u)
    return np.array(ys), np.array(us)


def test_multichannel_stepping_equals_the_single_channel_controller():
    """Same displacement and reference sequences -> the same commands per channel, to 1e-12."""
    configs = [_config(), _config(mode="fixed", angle_deg=3.0),
               _config(mode="gain_only", loop_gain=10.0)]
    n = 3000
    t = np.arange(n) * 1e-3
    refs = [1.0 * np.sin(2 * np.pi * 1.0 * t), -0.7 + 0.5 * np.sin(2 * np.pi * 2.0 * t),
            np.where(t > 1.0, 1.2, 0.3)]
    plants = [make_transducer("piezo", gain=g, weights_seed=s) for g, s in
              ((1.0, None), (1.3, 1), (0.8, 2))]
    recorded = [_closed_loop_record(c, p, r) for c, p, r in zip(configs, plants, refs)]
    ys = np.array([rec[0] for rec in recorded])

    loops = ChannelLoops.from_configs(configs, safe_command=[0.0] * 3,
                                      displacement_timeout_s=[0.05] * 3, t_start=0.0)
    multi = np.empty((3, n))
    for k in range(n):
        tk = (k + 1) * 1e-3
        multi[:, k] = loops.cycle(tk, [r[k] for r in refs], [0.0] * 3, ys[:, k], [tk] * 3)

    for i, config in enumerate(configs):
        single = recorded[i][1]
        assert np.max(np.abs(multi[i] - single)) <= 1e-12, config.mode
        # the bare PhaserController: reset at the first sample from the safe command, then step
        ctrl = make_controller(config)
        ctrl.reset(ys[i, 0], 0.0)
        bare = np.array([ctrl.step(refs[i][k], ys[i, k]) for k in range(n)])
        assert np.max(np.abs(multi[i] - bare)) <= 1e-12, config.mode
    # three different loops: the channels' commands are not one another's
    assert np.min([np.max(np.abs(multi[0] - multi[j])) for j in (1, 2)]) > 0.1


def test_equal_configurations_share_a_design_but_not_its_state():
    c = _config(mode="fixed")
    a, b = design_channels([c, c])
    assert a is not b
    a.reset(0.0, 0.0)
    b.reset(0.0, 0.0)
    ua = [a.step(0.5, 0.0) for _ in range(10)]
    assert b.step(0.5, 0.0) == ua[0]  # b was not advanced by a's steps
    with pytest.raises(ValueError, match="2 values for 3 channels"):
        check_length([1.0, 2.0], 3)


def test_channel_plants_differ_by_gain_and_weights_seed():
    u = 3.0 * np.sin(np.linspace(0.0, 12.0, 2000)) * np.linspace(1.0, 0.2, 2000)
    base = make_transducer("piezo").simulate(u)
    doubled = make_transducer("piezo", gain=2.0).simulate(u)
    assert np.allclose(doubled, 2.0 * base, rtol=1e-12, atol=1e-12)
    s1 = make_transducer("piezo", weights_seed=1).simulate(u)
    s1b = make_transducer("piezo", weights_seed=1).simulate(u)
    s2 = make_transducer("piezo", weights_seed=2).simulate(u)
    assert np.array_equal(s1, s1b)
    # noise-free plants: differences of 0.5 % of the output peak are the weights' alone
    # (the piezo's hysteresis is 6..22 % of its output)
    peak = np.max(np.abs(base))
    assert np.max(np.abs(s1 - base)) > 0.005 * peak and np.max(np.abs(s1 - s2)) > 0.005 * peak
    sma = make_transducer("sma", gain=1.5, weights_seed=3)  # split-normal spread: a tuple
    assert np.all(np.isfinite(sma.simulate(np.linspace(0.0, 1.0, 50))))
    with pytest.raises(ValueError, match="gain"):
        make_transducer("piezo", gain=0.0)


@pytest.mark.parametrize("names, match", [([], "at least one"), (["x", "x"], "more than once"),
                                          (["x", "1a"], "not a ROS name"),
                                          (["x", "a.b"], "not a ROS name")])
def test_channel_names_are_checked(names, match):
    with pytest.raises(ValueError, match=match):
        check_channel_names(names)


# ------------------------------------------------------------------- over DDS
def _params_file(tmp_path, actuator_extra: str = "", controller_extra: str = "",
                 controller: str = "multi_controller") -> str:
    """The three-axis parameter file (channel names quoted: YAML reads a bare y as true)."""
    # /**/: the sections apply in any namespace (the lifecycle test's nodes are in /mclc)
    lines = ["/**/multi_actuator:", "  ros__parameters:", '    channels: ["x", "y", "z"]',
             "    command_timeout_s: 30.0"]
    for ch in CHANNELS:
        p = PLANTS[ch]
        lines += [f'    "{ch}":', "      preset: piezo", f"      gain: {p['gain']}",
                  f"      weights_seed: {p['weights_seed']}",
                  f"      safe_command: {SAFE[ch]}"]
    lines += [actuator_extra, f"/**/{controller}:", "  ros__parameters:",
              '    channels: ["x", "y", "z"]']
    for ch in CHANNELS:
        lines += [f'    "{ch}":'] + [f"      {k}: {v}" for k, v in MODES[ch].items()]
        lines += ["      setpoint_min: -3.0", "      setpoint_max: 3.0"]
    lines.append(controller_extra)
    path = tmp_path / "three_axes.yaml"
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _values(msg) -> tuple:
    return stamp_to_ns(msg.header.stamp), tuple(msg.values)


@pytest.fixture(scope="module")
def graph(_node_log_dir, tmp_path_factory):
    """One multi_actuator and one multi_controller, three channels, autostart; one probe."""
    started = []
    probe = RosProbe("test_multichannel_probe")
    path = _params_file(tmp_path_factory.mktemp("multichannel"))
    try:
        for name in ("multi_actuator", "multi_controller"):
            conftest.spawn_node(name, "--params-file", path, log_dir=_node_log_dir,
                                registry=started)
        diags = probe.diagnostics()
        disp = probe.record(ChannelValues, "displacement", CONTROL_QOS, _values)
        probe.wait_for(lambda: diags.level("multi_controller: channel z") is not None
                       and diags.level("multi_actuator: channel z") is not None, START_S,
                       "both nodes' channel diagnostics")
        sp = {ch: probe.publisher(Float64, f"{ch}/setpoint", SETPOINT_QOS) for ch in CHANNELS}
        stamped = probe.publisher(ChannelValues, "setpoint_stamped", SETPOINT_STREAM_QOS)
        yield probe, diags, disp, sp, stamped, started
    finally:
        probe.close()
        for node in reversed(started):
            code = node.stop()
            print(f"\n--- {node!r} exit {code}; output:\n{node.output()[-4000:]}")


def _settled(disp, targets, n: int = 100) -> bool:
    last = disp.items[-n:]
    return len(last) == n and all(abs(v[i] - targets[i]) < TOL for _, v in last
                                  for i in range(len(targets)) if targets[i] is not None)


def _stamped_msg(probe, values) -> ChannelValues:
    msg = ChannelValues()
    msg.header.stamp = probe.node.get_clock().now().to_msg()
    msg.values = [float(v) for v in values]
    return msg


def _drive(probe, disp, publish, targets, what: str, timeout_s: float = 60.0) -> None:
    """Publish (every 0.2 s) until every channel has settled on its target."""
    def done():
        publish()
        probe.spin_for(0.2)
        return _settled(disp, targets)
    probe.wait_for(done, timeout_s, what)


def _count(diags, name: str, key: str) -> int:
    v = diags.value(name, key)
    return -1 if v is None else int(float(v))


def test_three_channels_each_track_their_own_setpoint(graph):
    probe, diags, disp, sp, stamped, _ = graph
    targets = (0.5, -0.7, 1.2)

    def per_channel():
        for ch, r in zip(CHANNELS, targets):
            sp[ch].publish(Float64(data=r))
    _drive(probe, disp, per_channel, targets, "each channel on its <channel>/setpoint")
    targets = (-0.4, 0.9, 0.2)
    _drive(probe, disp, lambda: stamped.publish(_stamped_msg(probe, targets)), targets,
           "each channel on setpoint_stamped")
    probe.spin_for(1.5)  # a report after the settling
    for ch in CHANNELS:
        assert diags.level(f"multi_controller: channel {ch}") == "OK", diags.latest
        assert _count(diags, f"multi_controller: channel {ch}", "Rejected setpoints non-finite") == 0


def test_nan_on_one_channel_is_that_channels_alone(graph):
    probe, diags, disp, sp, stamped, _ = graph
    start = (0.3, -0.3, 0.6)
    _drive(probe, disp, lambda: stamped.publish(_stamped_msg(probe, start)), start,
           "the start setpoints")
    # y's value NaN: x and z take their new setpoints, y stays on its old one
    new = (-0.5, math.nan, 1.0)
    _drive(probe, disp, lambda: stamped.publish(_stamped_msg(probe, new)), (-0.5, -0.3, 1.0),
           "x and z on their new setpoints, y on its old one")
    name = "multi_controller: channel {}"
    probe.wait_for(lambda: _count(diags, name.format("y"), "Rejected setpoints non-finite") >= 1,
                   10.0, "y's NaN counted")
    assert _count(diags, name.format("x"), "Rejected setpoints non-finite") == 0
    assert _count(diags, name.format("z"), "Rejected setpoints non-finite") == 0
    # WARN in the report after the refusal (refusals since the last report), x never
    probe.wait_for(lambda: ("multi_controller: channel y", "WARN") in
                   {(n, lv) for n, lv, _ in diags.history}, 10.0, "y's WARN report")
    assert ("multi_controller: channel x", "WARN") not in {(n, lv) for n, lv, _ in diags.history}
    # the per-channel topic: a NaN on y/setpoint is y's
    before = _count(diags, name.format("y"), "Rejected setpoints non-finite")
    sp["y"].publish(Float64(data=math.nan))
    probe.wait_for(lambda: _count(diags, name.format("y"), "Rejected setpoints non-finite")
                   > before, 10.0, "y/setpoint NaN counted")
    assert _count(diags, name.format("x"), "Rejected setpoints non-finite") == 0
    assert _settled(disp, (-0.5, -0.3, 1.0))
    # a NaN command value for y at the actuator: refused and counted for y only
    cmd = probe.publisher(ChannelValues, "command", CONTROL_QOS)
    aname = "multi_actuator: channel {}"

    def inject():
        cmd.publish(_stamped_msg(probe, (0.0, math.nan, 0.0)))
        probe.spin_for(0.05)
        return _count(diags, aname.format("y"), "Non-finite commands") >= 1
    probe.wait_for(inject, 20.0, "the actuator counting y's NaN command")
    assert _count(diags, aname.format("x"), "Non-finite commands") == 0
    assert _count(diags, aname.format("z"), "Non-finite commands") == 0
    probe.node.destroy_publisher(cmd)
    _drive(probe, disp, lambda: None, (-0.5, -0.3, 1.0), "the loops back after the injection")


def test_wrong_length_messages_are_refused_and_counted(graph):
    probe, diags, disp, sp, stamped, started = graph
    cmd = probe.publisher(ChannelValues, "command", CONTROL_QOS)

    def inject():
        cmd.publish(_stamped_msg(probe, (0.0, 0.0)))
        stamped.publish(_stamped_msg(probe, (1.0, 1.0, 1.0, 1.0)))
        probe.spin_for(0.05)
        return (_count(diags, "multi_actuator: messages", "command of the wrong length") >= 1
                and _count(diags, "multi_controller: messages",
                           "setpoint_stamped of the wrong length") >= 1)
    probe.wait_for(inject, 20.0, "both refusals counted")
    probe.node.destroy_publisher(cmd)
    assert all(node.alive() for node in started)
    targets = (0.25, 0.5, -0.25)
    _drive(probe, disp, lambda: stamped.publish(_stamped_msg(probe, targets)), targets,
           "the loops closed after the refusals")


# ------------------------------------------------------------------ lifecycle
def _state(probe, node: str) -> str:
    return probe.client.call(GetState, f"{node}/get_state", GetState.Request(), 30.0) \
        .current_state.label


def _set_state(probe, node: str, label: str) -> bool:
    resp = probe.client.call(GetAvailableTransitions, f"{node}/get_available_transitions",
                             GetAvailableTransitions.Request(), 30.0)
    ids = {t.transition.label: t.transition.id for t in resp.available_transitions}
    if label not in ids:
        return False
    req = ChangeState.Request(transition=Transition(id=ids[label], label=label))
    return probe.client.call(ChangeState, f"{node}/change_state", req, 60.0).success


def test_lifecycle_leaves_every_channel_at_its_safe_command_when_inactive(
        spawn_node, tmp_path):
    path = _params_file(tmp_path)
    ns = "/mclc"
    spawn_node("multi_actuator", "--params-file", path, "-r", f"__ns:={ns}",
               "-p", "autostart:=false")
    spawn_node("multi_controller", "--params-file", path, "-r", f"__ns:={ns}")
    safe = tuple(SAFE[ch] for ch in CHANNELS)
    with RosProbe("test_multichannel_lifecycle") as probe:
        applied = probe.record(ChannelValues, f"{ns}/command_applied", CONTROL_QOS, _values)
        commands = probe.record(ChannelValues, f"{ns}/command", CONTROL_QOS, _values)
        act, ctl = f"{ns}/multi_actuator", f"{ns}/multi_controller"
        for node, goal in ((act, "unconfigured"), (ctl, "active")):
            probe.client.wait_for_service(GetState, f"{node}/get_state", START_S)
            probe.wait_for(lambda: _state(probe, node) == goal, START_S, f"{node} {goal}")
        probe.spin_for(1.0)
        assert len(applied) == 0, "an unconfigured actuator published"

        assert _set_state(probe, act, "configure")
        assert _state(probe, act) == "inactive"
        probe.wait_for(lambda: len(applied) > 50, 30.0, "command_applied while inactive")
        assert all(v == safe for _, v in applied.items), applied.items[-3:]

        sps = {ch: probe.publisher(Float64, f"{ns}/{ch}/setpoint", SETPOINT_QOS)
               for ch in CHANNELS}
        assert _set_state(probe, act, "activate")
        targets = (0.4, -0.4, 0.8)

        def commanded():
            for ch, r in zip(CHANNELS, targets):
                sps[ch].publish(Float64(data=r))
            probe.spin_for(0.2)
            last = applied.items[-50:]
            return len(last) == 50 and all(abs(v[i] - safe[i]) > 0.05 for _, v in last
                                           for i in range(3))
        try:
            probe.wait_for(commanded, 60.0, "the controller's commands applied on every channel")
        except TimeoutError as exc:
            raise AssertionError(f"{exc}: {len(applied)} applied, last {applied.items[-3:]}; "
                                 f"{len(commands)} commands, last {commands.items[-3:]}") from None

        assert _set_state(probe, act, "deactivate")
        t_reply = probe.node.get_clock().now().nanoseconds
        probe.spin_for(1.0)
        after = [v for ns_, v in applied.items if ns_ > t_reply]
        assert len(after) > 50 and all(v == safe for v in after), after[:3]

        assert _set_state(probe, ctl, "deactivate")
        assert _state(probe, ctl) == "inactive"
        probe.spin_for(0.5)  # commands in flight
        n = len(commands)
        probe.spin_for(1.0)
        assert len(commands) == n, "an inactive controller commanded"
        assert _set_state(probe, ctl, "activate")
        probe.wait_for(lambda: len(commands) > n + 50, 30.0, "commands after activate")

        assert _set_state(probe, act, "cleanup")
        assert _state(probe, act) == "unconfigured"
        assert _set_state(probe, act, "configure") and _set_state(probe, act, "activate")
        probe.wait_for(commanded, 60.0, "the loops closed again after cleanup, configure")


# ------------------------------------------------------------------ the benchmark
@pytest.mark.timeout(300)
def test_bench_loop_channels_smoke(tmp_path):
    """bench loop --channels 2 --separate-max 2 --seconds 2: both layouts, every key, sane values.

    On a domain of its own: this module's graph (a multi_controller of the same name, whose
    /diagnostics the benchmark would read as its own) is still up on the session's."""
    import json
    import os
    import subprocess
    import sys

    from phaser_ros.apps.bench.channels import LAYOUT_KEYS
    from phaser_ros.ros.processes import pick_domain_id

    domain = pick_domain_id()
    while domain == conftest.DOMAIN_ID:
        domain = pick_domain_id()

    out = tmp_path / "channels.json"
    cmd = [sys.executable, str(conftest.REPO / "bench" / "loop.py"), "--channels", "2",
           "--separate-max", "2", "--seconds", "2", "--warmup-s", "0.5", "--json", str(out),
           "--domain-id", str(domain), "--log-dir", str(tmp_path / "logs")]
    proc = subprocess.run(cmd, env=conftest.ros_env(ROS_DOMAIN_ID=str(domain)),
                          capture_output=True, text=True,
                          timeout=280)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = json.loads(out.read_text())["results"]
    assert [(r["channels"], r["layout"], r["processes"]) for r in rows] == [
        (2, "multi", 2), (2, "separate", 4)]
    for r in rows:
        assert set(LAYOUT_KEYS) <= set(r), r
        assert r["rate_hz"] > 0 and isinstance(r["skipped"], int) and r["skipped"] >= 0
        assert 0.0 < r["latency_p50_us"] and r["period_p99_us"] > 0
        for key in ("cpu_controller_percent", "cpu_actuator_percent"):
            assert 0.0 < r[key] < 100.0 * (os.cpu_count() or 1), (key, r)
    assert "| 2 | multi | 2 |" in proc.stdout and "| 2 | separate | 4 |" in proc.stdout


# ------------------------------------------------- per-channel stale sensor, parameters
def test_a_stale_sensor_on_one_channel_is_that_channels_alone(spawn_node, tmp_path):
    """This probe stands in for the actuator (a real publisher of ``displacement``): y's
    value NaN in every sample -> y's feedback goes stale, y holds, then commands its own
    safe command (ERROR in its diagnostics); x and z keep closing their loops."""
    ns = "/mcstale"
    # x and z: a feedback timeout of 1 s, so that this Python publisher's own pauses (a
    # loaded machine) are not what is tested; y: the default 0.05 s (its values are NaN)
    path = _params_file(tmp_path, controller_extra='    feedback_wait_us: 0.0\n'
                        '    "y": {safe_command: 0.3, stale_hold_s: 0.2}\n'
                        '    "x": {displacement_timeout_s: 1.0}\n'
                        '    "z": {displacement_timeout_s: 1.0}',
                        controller="multi_controller_stale")
    # a node name of its own: /diagnostics names are "<node name>: ...", and the module's
    # graph (its own multi_controller) is still up
    spawn_node("multi_controller", "--params-file", path, "-r", f"__ns:={ns}",
               "-r", "__node:=multi_controller_stale")
    with RosProbe("test_multichannel_stale") as probe:
        diags = probe.diagnostics()
        cmds = probe.record(ChannelValues, f"{ns}/command", CONTROL_QOS, _values)
        disp = probe.publisher(ChannelValues, f"{ns}/displacement", CONTROL_QOS)
        sp = {ch: probe.publisher(Float64, f"{ns}/{ch}/setpoint", SETPOINT_QOS)
              for ch in CHANNELS}
        name = "multi_controller_stale: channel {}"
        probe.wait_for(lambda: diags.level(name.format("z")) is not None, START_S,
                       "the controller's channel diagnostics")

        def feed(values, done):
            def step():
                for ch in CHANNELS:
                    sp[ch].publish(Float64(data=0.5))
                for _ in range(20):  # ~200 Hz
                    disp.publish(_stamped_msg(probe, values))
                    probe.spin_for(0.005)
                return done()
            return step

        def levels():
            return tuple(diags.level(name.format(ch)) for ch in CHANNELS)
        # every channel fresh first, then y's sensor NaN
        probe.wait_for(feed((0.0, 0.0, 0.0), lambda: levels() == ("OK",) * 3), 60.0,
                       "every channel on fresh feedback")

        def y_safe():
            last = cmds.items[-20:]
            # the report's counters may precede the loop's next cycle (the one that marks the
            # episode): wait for a report that has counted it too
            return (levels() == ("OK", "ERROR", "OK") and len(last) == 20
                    and all(v[1] == 0.3 and v[0] > 0.3 and v[2] > 0.3 for _, v in last)
                    and _count(diags, name.format("y"), "Stale events") >= 1)
        probe.wait_for(feed((0.0, math.nan, 0.0), y_safe), 60.0,
                       "y at its safe command 0.3 on a NaN sensor, x and z closing their loops")
        assert _count(diags, name.format("y"), "Non-finite displacements") > 0
        assert _count(diags, name.format("x"), "Non-finite displacements") == 0
        assert _count(diags, name.format("x"), "Stale events") == 0


def test_channel_parameters_live_and_refused(graph):
    probe, diags, disp, sp, stamped, _ = graph
    node = "/multi_controller"
    ok = probe.client.set_parameters(node, {"y.safe_command": 0.125})
    assert ok[0].successful, ok[0].reason
    probe.wait_for(lambda: diags.value("multi_controller: channel y", "Safe command") == "0.125",
                   10.0, "y's new safe command in force")
    assert diags.value("multi_controller: channel x", "Safe command") == "0"
    # a design change: accepted, designed in the worker, swapped in; the others untouched
    live = probe.client.set_parameters(node, {"x.mode": "fixed", "x.loop_gain": 12.0})
    assert all(r.successful for r in live), [r.reason for r in live]
    xname = "multi_controller: channel x"
    probe.wait_for(lambda: diags.value(xname, "Mode") == "fixed"
                   and diags.value(xname, "Loop gain") == "12"
                   and "in force" in (diags.value(xname, "Last live design") or ""), 120.0,
                   "x's new design in force")
    assert diags.value("multi_controller: channel y", "Mode") == "fixed"
    assert diags.value("multi_controller: channel z", "Mode") == "gain_only"
    targets = (0.6, -0.2, 0.4)
    _drive(probe, disp, lambda: stamped.publish(_stamped_msg(probe, targets)), targets,
           "every channel tracking after x's live redesign")
    crossed = probe.client.set_parameters(node, {"x.band_hz": [10.0, 1.0]})
    assert not crossed[0].successful and "channel x" in crossed[0].reason, crossed[0].reason
    out_of_limits = probe.client.set_parameters(node, {"z.safe_command": 99.0})
    assert not out_of_limits[0].successful and "command_max" in out_of_limits[0].reason
    read_only = probe.client.set_parameters(node, {"channels": ["x"]})
    assert not read_only[0].successful
    assert probe.client.get_parameters(node, ["x.loop_gain", "z.loop_gain"]) == {
        "x.loop_gain": 12.0, "z.loop_gain": 10.0}


@pytest.mark.parametrize("node, args, words", [
    ("multi_controller", ("-p", 'channels:=["x", "x"]'), ("listed more than once",)),
    ("multi_actuator", ("-p", 'channels:=["x", "1a"]'), ("not a ROS name token",)),
    ("multi_actuator", ("-p", 'channels:=["a", "b"]', "-p", "b.preset:=sma"),
     ("different rates", "set rate_hz")),
])
def test_contradicting_read_only_channel_parameters_end_the_node_at_start(spawn_node, node,
                                                                          args, words):
    """Read-only parameters no configure can fix: exit code 2 with the reason, as the
    single-channel nodes' contradicting read-only parameters."""
    proc = spawn_node(node, *args)
    proc.proc.wait(timeout=START_S)
    assert proc.proc.returncode == 2, proc.output()[-2000:]
    assert all(w in proc.output() for w in words), proc.output()[-2000:]
