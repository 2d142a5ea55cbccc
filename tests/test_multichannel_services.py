"""Multi-channel nodes: per-channel drivers, per-channel enable, reset (issue 22 leftovers).

Properties checked, over real DDS on loopback (one ``multi_actuator`` and one
``multi_controller`` in child processes, the instrument emulator in a third;
no timed assertions -- every wait is "until, at most"):

* per-channel drivers: channel x drives the emulated instrument through the
  ``visa`` driver (``x.driver: visa``, ``x.visa.resource``), y and z their
  simulated transducers; each channel tracks its own setpoint, and the
  emulator applies x's commands;
* a garbled and a vanished instrument on x (the emulator's ``garble 50``,
  ``drop``): the emulator's record shows x's safe command applied, x's
  diagnostics entry is ERROR saying what happened, the fault is counted in
  it, and x resumes by itself; y and z never leave the controller's
  commands and their entries are never ERROR;
* ``~/switch_channels`` (``msg_defs/SwitchChannels``): disabling y holds y's
  command exactly (the last one it computed), while x and z take new
  setpoints and track them; enabling y closes its loop again and it tracks;
  an unknown channel or a channel in both lists is refused and nothing
  changes;
* the per-channel state outlives a deactivate / activate of the controller;
  ``~/enable`` acts on every channel;
* ``~/reset``: every channel's refused-setpoint counters cleared, the loops
  keep tracking (every displacement after the reset within the settling
  tolerance: no jump);
* a plug-in driver (entry-point group ``phaser_ros.drivers``) on one channel,
  its parameters under the channel key (``y.labstage.gain``);
* a channel's driver that cannot be made (an unknown driver, a sim-only
  parameter with another driver, instrument waits that add up beyond the
  period) refuses ``configure`` with the reason naming the channel; the node
  stays up, unconfigured.
"""

from __future__ import annotations

import math

import pytest

import conftest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from lifecycle_msgs.msg import Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetAvailableTransitions  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402

from msg_defs.msg import ChannelValues  # noqa: E402
from msg_defs.srv import SwitchChannels  # noqa: E402
from phaser_ros.ros.qos import CONTROL_QOS, SETPOINT_QOS  # noqa: E402
from phaser_ros.ros.stamps import stamp_to_ns  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

START_S = 90.0
TOL = 0.06  # settled: |y - r| below this (output units), as test_multichannel
CHANNELS = ("x", "y", "z")
#: safe commands far from the commands the loops settle at (|u| < 1.5 for these setpoints)
SAFE = {"x": -2.0, "y": 2.5, "z": -3.0}
NS = "/mcdrv"
ACT, CTL = "mcd_actuator", "mcd_controller"  # names of their own: /diagnostics "<name>: ..."


def _params_file(path, resource: str) -> str:
    lines = [f"/**/{ACT}:", "  ros__parameters:", '    channels: ["x", "y", "z"]',
             "    command_timeout_s: 0.5", "    diagnostics_period_s: 0.25",
             '    "x":', "      driver: visa", f"      safe_command: {SAFE['x']}",
             "      visa:", f'        resource: "{resource}"',
             '    "y":', "      gain: 1.3", "      weights_seed: 1",
             f"      safe_command: {SAFE['y']}",
             '    "z":', "      gain: 0.8", "      weights_seed: 2",
             f"      safe_command: {SAFE['z']}",
             f"/**/{CTL}:", "  ros__parameters:", '    channels: ["x", "y", "z"]',
             "    diagnostics_period_s: 0.25"]
    for ch in CHANNELS:
        lines += [f'    "{ch}":', "      mode: gain_only", "      loop_gain: 10.0",
                  "      setpoint_min: -3.0", "      setpoint_max: 3.0"]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _values(msg) -> tuple:
    return stamp_to_ns(msg.header.stamp), tuple(msg.values)


@pytest.fixture(scope="module")
def graph(_node_log_dir, tmp_path_factory):
    """The emulator, the two nodes (x on visa, y and z on sim), a probe with recorders."""
    started = []
    emu = conftest.EmulatorProcess(conftest.ros_env())
    probe = RosProbe("test_multichannel_services_probe")
    path = _params_file(tmp_path_factory.mktemp("mcdrv") / "drivers.yaml", emu.resource)
    try:
        for name, node in (("multi_actuator", ACT), ("multi_controller", CTL)):
            conftest.spawn_node(name, "--params-file", path, "-r", f"__ns:={NS}",
                                "-r", f"__node:={node}", log_dir=_node_log_dir,
                                registry=started)
        diags = probe.diagnostics()
        disp = probe.record(ChannelValues, f"{NS}/displacement", CONTROL_QOS, _values)
        applied = probe.record(ChannelValues, f"{NS}/command_applied", CONTROL_QOS, _values)
        cmds = probe.record(ChannelValues, f"{NS}/command", CONTROL_QOS, _values)
        probe.wait_for(lambda: diags.level(f"{CTL}: channel z") is not None
                       and diags.level(f"{ACT}: channel z") is not None, START_S,
                       "both nodes' channel diagnostics")
        sp = {ch: probe.publisher(Float64, f"{NS}/{ch}/setpoint", SETPOINT_QOS)
              for ch in CHANNELS}
        yield dict(probe=probe, diags=diags, disp=disp, applied=applied, cmds=cmds, sp=sp,
                   emu=emu, started=started)
    finally:
        probe.close()
        for node in reversed(started):
            code = node.stop()
            print(f"\n--- {node!r} exit {code}; output:\n{node.output()[-4000:]}")
        print(f"emulator exit {emu.close()}")


def _settled(disp, targets, n: int = 100) -> bool:
    """The last ``n`` displacements within TOL of the targets (None: not checked). An
    instrument channel's NaN (no new sample that tick) is skipped, but most must be there."""
    last = disp.items[-n:]
    if len(last) < n:
        return False
    for i, r in enumerate(targets):
        if r is None:
            continue
        vals = [v[i] for _, v in last if v[i] == v[i]]
        if len(vals) < n // 2 or any(abs(v - r) >= TOL for v in vals):
            return False
    return True


def _publish(g, targets) -> None:
    for ch, r in zip(CHANNELS, targets):
        if r is not None:
            g["sp"][ch].publish(Float64(data=float(r)))


def _drive(g, targets, what: str, timeout_s: float = 60.0, check=None) -> None:
    """Publish the setpoints (every 0.2 s) until every channel named has settled on its own."""
    probe = g["probe"]
    shown = tuple(targets if check is None else check)

    def done():
        _publish(g, targets)
        probe.spin_for(0.2)
        return _settled(g["disp"], shown)
    probe.wait_for(done, timeout_s, what)


def _count(diags, name: str, key: str) -> int:
    v = diags.value(name, key)
    return -1 if v is None else int(float(v))


def _call(g, srv, service: str, request):
    return g["probe"].client.call(srv, f"{NS}/{CTL}/{service}", request, 30.0)


def _switch(g, enable=(), disable=()):
    return _call(g, SwitchChannels, "switch_channels",
                 SwitchChannels.Request(enable=list(enable), disable=list(disable)))


def _enabled(g) -> tuple:
    return tuple(g["diags"].value(f"{CTL}: channel {ch}", "Enabled") for ch in CHANNELS)


def _wait_enabled(g, want: tuple, what: str) -> None:
    text = tuple("true" if w else "false" for w in want)
    g["probe"].wait_for(lambda: _enabled(g) == text, 20.0, what)


# ------------------------------------------------------------------ drivers
def test_a_visa_channel_and_sim_channels_track_and_an_instrument_fault_is_its_own(graph):
    g = graph
    probe, diags, emu, applied = g["probe"], g["diags"], g["emu"], g["applied"]
    targets = (0.5, -0.5, 0.8)
    _drive(g, targets, "x through the emulator, y and z simulated, each on its setpoint")
    xname = f"{ACT}: channel x"
    assert diags.value(xname, "Driver") == "visa"
    assert diags.value(xname, "Resource") == emu.resource
    assert diags.value(f"{ACT}: channel y", "Driver") == "sim"
    stats = emu.stats()
    assert stats["connections"] == 1 and stats["commands"] > 500, stats
    # the instrument applies x's commands (those the loop settles at, not the safe command)
    assert abs(stats["applied"] - SAFE["x"]) > 0.5, stats

    for fault, words in (("garble 50", ("does not parse",)), ("drop", ("connection lost",))):
        n0 = len(diags.history)
        k0 = len(applied)
        faults0 = _count(diags, xname, "Fault episodes")
        reply = emu.control(fault)
        assert reply.startswith("ok "), reply
        t0 = float(reply.split()[1])

        def x_errors():
            return [m for n, lv, m in diags.history[n0:] if n == xname and lv == "ERROR"]
        probe.wait_for(lambda: bool(x_errors()), 30.0, f"{fault}: x's ERROR")

        def resumed():
            rows = emu.applied_since(t0)
            at = next((i for i, (_, u) in enumerate(rows) if u == SAFE["x"]), None)
            return at is not None and any(abs(u - SAFE["x"]) > 0.5 for _, u in rows[at:])
        probe.wait_for(resumed, 30.0, f"{fault}: x at its safe command, then commanded again")
        probe.wait_for(lambda: diags.level(xname) in ("OK", "WARN")
                       and _count(diags, xname, "Fault episodes") > faults0, 30.0,
                       f"{fault}: x's entry without error again, the fault counted")
        _drive(g, targets, f"{fault}: every channel on its setpoint again")
        seen = " ".join(x_errors())
        assert all(w in seen for w in words), seen
        # the other channels: never an ERROR entry, never their safe command
        for ch in ("y", "z"):
            name = f"{ACT}: channel {ch}"
            assert (name, "ERROR") not in {(n, lv) for n, lv, _ in diags.history[n0:]}, ch
            i = CHANNELS.index(ch)
            assert all(v[i] != SAFE[ch] for _, v in applied.items[k0:]), ch
        print(f"{fault}: x's ERROR {x_errors()[0]!r}")
    assert all(node.alive() for node in g["started"])


# ------------------------------------------------------------------ enable, reset
def test_switch_channels_opens_one_loop_bumplessly_and_leaves_the_others(graph):
    g = graph
    probe, cmds, disp = g["probe"], g["cmds"], g["disp"]
    first = (0.4, 0.3, -0.4)
    _drive(g, first, "every channel on its first setpoint")
    before = cmds.items[-1][1][1]
    resp = _switch(g, disable=["y"])
    assert resp.success and "y: loop opened" in resp.message, resp.message
    k0 = len(cmds)
    _wait_enabled(g, (True, False, True), "y disabled, x and z enabled")
    # x and z take new setpoints; y's (also changed) is not acted on: its command is held
    second = (-0.3, -0.6, 0.6)
    _drive(g, second, "x and z on their new setpoints while y is open",
           check=(second[0], first[1], second[2]))
    held = [v[1] for _, v in cmds.items[k0:]]
    assert len(held) > 100 and len(set(held)) == 1, sorted(set(held))[:5]
    assert abs(held[0] - before) < 0.05, (held[0], before)  # bumpless: the last command held
    # refused whole: nothing changes
    for bad in (dict(disable=["w"]), dict(enable=["x"], disable=["x"]), {}):
        resp = _switch(g, **bad)
        assert not resp.success and "nothing changed" in resp.message, (bad, resp.message)
    probe.spin_for(0.6)
    assert _enabled(g) == ("true", "false", "true")
    resp = _switch(g, enable=["y"])
    assert resp.success and "y: loop closed" in resp.message, resp.message
    _drive(g, second, "y on its new setpoint once enabled again")
    assert len(disp) > 0


def test_per_channel_state_outlives_deactivate_and_enable_acts_on_every_channel(graph):
    g = graph
    probe = g["probe"]
    node = f"{NS}/{CTL}"

    def set_state(label: str) -> bool:
        resp = probe.client.call(GetAvailableTransitions, f"{node}/get_available_transitions",
                                 GetAvailableTransitions.Request(), 30.0)
        ids = {t.transition.label: t.transition.id for t in resp.available_transitions}
        req = ChangeState.Request(transition=Transition(id=ids[label], label=label))
        return probe.client.call(ChangeState, f"{node}/change_state", req, 60.0).success

    assert _switch(g, disable=["z"]).success
    _wait_enabled(g, (True, True, False), "z disabled")
    assert set_state("deactivate")
    _wait_enabled(g, (False, False, False), "every loop open while inactive")
    assert set_state("activate")
    _wait_enabled(g, (True, True, False), "after activate: x and y closed, z still open")
    resp = _call(g, SetBool, "enable", SetBool.Request(data=False))
    assert resp.success and resp.message.count("loop opened") == 2, resp.message
    _wait_enabled(g, (False, False, False), "~/enable false: every loop open")
    k0 = len(g["cmds"])
    probe.spin_for(0.5)
    held = g["cmds"].items[k0:]
    assert len(held) > 50 and len({v for _, v in held}) == 1, held[:3]  # every command held
    resp = _call(g, SetBool, "enable", SetBool.Request(data=True))
    assert resp.success and resp.message.count("loop closed") == 3, resp.message
    _wait_enabled(g, (True, True, True), "~/enable true: every loop closed")
    _drive(g, (0.2, -0.2, 0.3), "every channel tracking after ~/enable true")


def test_reset_clears_every_channels_counters_and_the_loops_go_on(graph):
    g = graph
    probe, diags, disp = g["probe"], g["diags"], g["disp"]
    targets = (-0.2, 0.5, 0.1)
    _drive(g, targets, "every channel on its setpoint")
    g["sp"]["y"].publish(Float64(data=math.nan))
    g["sp"]["z"].publish(Float64(data=99.0))  # beyond setpoint_max 3
    name = f"{CTL}: channel {{}}"
    probe.wait_for(lambda: _count(diags, name.format("y"), "Rejected setpoints non-finite") >= 1
                   and _count(diags, name.format("z"), "Rejected setpoints out of range") >= 1,
                   20.0, "the refusals counted")
    k0 = len(disp)
    resp = _call(g, Trigger, "reset", Trigger.Request())
    assert resp.success and "reset" in resp.message, resp.message
    probe.wait_for(lambda: _count(diags, name.format("y"), "Rejected setpoints non-finite") == 0
                   and _count(diags, name.format("z"), "Rejected setpoints out of range") == 0,
                   20.0, "the counters cleared")
    _drive(g, targets, "every channel still on its setpoint after the reset")
    after = disp.items[k0:]
    for i, r in enumerate(targets):  # no jump: every sample since the reset near the setpoint
        vals = [v[i] for _, v in after if v[i] == v[i]]
        assert vals and max(abs(v - r) for v in vals) < TOL, (CHANNELS[i], max(
            abs(v - r) for v in vals))


# ------------------------------------------------------------------ refusals
@pytest.mark.parametrize("channels, words", [
    ({"x": ["driver: visa", "visa: {resource: \"EMULATOR\"}"], "y": ["driver: nosuch"]},
     ("channel y: unknown driver 'nosuch'",)),
    ({"x": ["driver: visa", "gain: 2.0"]}, ("x.gain set, but channel x drives 'visa'",)),
    ({"x": ["driver: visa", "visa: {wait_us: 600.0}"],
      "y": ["driver: visa", "visa: {wait_us: 600.0}"]}, ("add up to 1200 us",)),
], ids=["unknown-driver", "sim-only-parameter", "waits-beyond-the-period"])
def test_a_channels_driver_refused_at_configure_with_the_reason(graph, spawn_node, tmp_path,
                                                                 channels, words):
    """The node stays up, unconfigured, with the reason (naming the channel) in its lifecycle
    report, as the single-channel actuator with an unreachable instrument."""
    name = f"mcd_refused_{len(tmp_path.name) % 1000}"
    lines = [f"/**/{name}:", "  ros__parameters:", f"    channels: {list(channels)}",
             "    diagnostics_period_s: 0.25"]
    for ch, entries in channels.items():
        lines += [f'    "{ch}":'] + ["      " + e.replace("EMULATOR", graph["emu"].resource)
                                     for e in entries]
    path = tmp_path / "refused.yaml"
    path.write_text("\n".join(lines) + "\n")
    node = spawn_node("multi_actuator", "--params-file", str(path), "-r", f"__node:={name}")
    diags = graph["diags"]
    report = f"{name}: lifecycle"
    graph["probe"].wait_for(
        lambda: any(all(w in m for w in words) for n, _, m in diags.history if n == report),
        START_S, "the configure refusal with its reason in /diagnostics")
    assert node.alive()
    assert node.stop() == 0
    assert "Traceback" not in node.output()


def test_a_plug_in_driver_on_one_channel_with_its_parameters_under_the_channel(
        graph, spawn_node, tmp_path):
    """``y.driver: labstage`` (an entry point of phaser_ros.drivers) with ``y.labstage.gain``:
    y's displacement is the plug-in's (gain times y's safe command, no controller here), x
    is simulated, the plug-in's status is in y's entry; ``x.visa.timeout_ms`` given for the
    sim channel x is logged as not declared."""
    conftest.install_labstage_plugin(tmp_path)
    name, ns = "mcd_plugin", "/mcplug"
    path = tmp_path / "plugin.yaml"
    path.write_text("\n".join([
        f"/**/{name}:", "  ros__parameters:", '    channels: ["x", "y"]',
        "    diagnostics_period_s: 0.25", '    "x": {safe_command: 0.5, visa: {timeout_ms: 5.0}}',
        '    "y": {driver: labstage, safe_command: 1.5, labstage: {gain: 2.5}}']) + "\n")
    probe, diags = graph["probe"], graph["diags"]
    disp = probe.record(ChannelValues, f"{ns}/displacement", CONTROL_QOS, _values)
    node = spawn_node("multi_actuator", "--params-file", str(path), "-r", f"__ns:={ns}",
                      "-r", f"__node:={name}",
                      env=conftest.ros_env(PYTHONPATH=str(tmp_path)))
    entry = f"{name}: channel y"
    probe.wait_for(lambda: len(disp) > 50 and diags.value(entry, "Gain") is not None, START_S,
                   "y's displacement and the plug-in's status")
    assert diags.value(entry, "Driver") == "labstage" and diags.value(entry, "Gain") == "2.5"
    assert diags.value(f"{name}: channel x", "Driver") == "sim"
    assert {v[1] for _, v in disp.items[-50:]} == {2.5 * 1.5}
    assert all(math.isfinite(v[0]) for _, v in disp.items[-50:])
    assert node.stop() == 0
    out = node.output()
    assert "Traceback" not in out
    # x is on sim: its visa.* is not declared, and the node says so rather than drop it silently
    assert "['x.visa.timeout_ms'] given but not declared" in out and "x.driver = 'sim'" in out
