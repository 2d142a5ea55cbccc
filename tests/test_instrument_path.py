"""The actuator node on the visa driver, over real DDS, against the instrument emulator.

Properties checked
------------------
* ``driver:=visa``: the node drives the emulated instrument over loopback
  TCP through PyVISA (pyvisa-py): the commands it receives are the ones the
  instrument applies, and ``command_applied`` echoes each one with its
  displacement's stamp;
* faults injected mid-run through the emulator -- 200 ms of silence, 50
  garbled replies, a dropped connection -- each puts the instrument at the
  safe command within one command timeout (the emulator's own record of
  applied commands says when), reports ``actuator: instrument`` ERROR in
  ``/diagnostics`` saying what happened, and the loop resumes by itself:
  the controller's command is applied again;
* the whole path as a user runs it: ``phaser-ros emulator`` ->
  ``actuator driver:=visa`` -> ``controller`` (``config/piezo.yaml``) ->
  ``monitor``: L and M come out of the monitor.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from msg_defs.msg import HysteresisMetrics, StampedScalar  # noqa: E402
from phaser_ros.ros.qos import CONTROL_QOS, METRICS_QOS  # noqa: E402
from phaser_ros.ros.runtime import now_ns  # noqa: E402
from phaser_ros.ros.stamps import set_stamp  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

from conftest import EmulatorProcess, install_labstage_plugin  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
START_S = 90.0
COMMAND_TIMEOUT_S = 0.5  # the actuator's default command_timeout_s
SAFE = 0.0
DRIVE = 1.0


@pytest.fixture
def probe():
    p = RosProbe("test_instrument_probe")
    yield p
    p.close()


@pytest.fixture
def emulator(ros_child_env):
    emu = EmulatorProcess(ros_child_env())
    yield emu
    assert emu.close() == 0


class CommandStream:
    """Publish ``command`` = DRIVE every 2 ms from a thread (a controller holding a setpoint)."""

    def __init__(self, pub) -> None:
        self.pub = pub
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        msg = StampedScalar()
        while self.running:
            set_stamp(msg.header, now_ns())
            msg.value = DRIVE
            self.pub.publish(msg)
            time.sleep(0.002)

    def stop(self) -> None:
        self.running = False
        self.thread.join(timeout=2.0)


@pytest.mark.parametrize("fault, words", [
    ("silence 200", ("no valid reading", "no reply to 'MEAS:POS?'")),
    ("garble 50", ("does not parse",)),
    ("drop", ("connection lost",)),
], ids=["silence-200ms", "garbled-50", "dropped-connection"])
def test_a_fault_puts_the_safe_command_reports_error_and_the_loop_resumes(
        spawn_node, probe, emulator, fault, words):
    emu = emulator
    diags = probe.diagnostics()
    applied = probe.record(StampedScalar, "command_applied", CONTROL_QOS,
                           transform=lambda m: m.value)
    pub = probe.publisher(StampedScalar, "command", CONTROL_QOS)
    act = spawn_node("actuator", params={"driver": "visa", "visa.resource": emu.resource,
                                         "safe_command": SAFE,
                                         "command_timeout_s": COMMAND_TIMEOUT_S,
                                         "diagnostics_period_s": 0.2})
    stream = CommandStream(pub)
    try:
        probe.wait_for(lambda: len(applied) > 0 and emu.stats()["applied"] == DRIVE, START_S,
                       "the instrument at the controller's command")
        probe.wait_for(lambda: diags.level("actuator: instrument") in ("OK", "WARN"), START_S,
                       "the instrument check without error")
        n0 = len(diags.history)  # the reports from here on are the fault's
        reply = emu.control(fault)
        assert reply.startswith("ok "), reply
        t0 = float(reply.split()[1])
        def errors():
            return [m for n, lvl, m in diags.history[n0:]
                    if n == "actuator: instrument" and lvl == "ERROR"]

        probe.wait_for(lambda: bool(errors()), 30.0, "actuator: instrument ERROR")

        def resumed():
            rows = emu.applied_since(t0)
            safe_at = next((i for i, (_, u) in enumerate(rows) if u == SAFE), None)
            return safe_at is not None and any(u == DRIVE for _, u in rows[safe_at:])

        probe.wait_for(resumed, 30.0, "the controller's command applied again after the fault")
        probe.wait_for(lambda: diags.level("actuator: instrument") in ("OK", "WARN"), 30.0,
                       "the instrument check without error again")
        rows = emu.applied_since(t0)
        t_safe = next(t for t, u in rows if u == SAFE)
        # every ERROR of the episode: while it lasted (what the report caught at its instant)
        # and the one after it ended (what it began with)
        seen = errors()
        print(f"{fault}: safe command at the instrument {1e3 * (t_safe - t0):.1f} ms after the "
              f"fault began; ERROR: {seen[0]!r}")
        assert t_safe - t0 <= COMMAND_TIMEOUT_S, (t_safe - t0, rows[:5])
        text = " ".join(seen)
        assert all(w in text for w in words), seen
        assert act.alive()
    finally:
        stream.stop()
    assert act.stop() == 0
    log = act.output()
    assert "Traceback" not in log
    assert "instrument:" in log  # the driver's events are logged


def test_an_unreachable_instrument_fails_configure_with_the_reason(
        spawn_node, probe):
    diags = probe.diagnostics()
    act = spawn_node("actuator", params={"driver": "visa",
                                         "visa.resource": "TCPIP::127.0.0.1::1::SOCKET",
                                         "visa.open_timeout_ms": 300.0,
                                         "diagnostics_period_s": 0.2})
    probe.wait_for(lambda: diags.level("actuator: lifecycle") is not None, START_S,
                   "the actuator's lifecycle report")
    probe.wait_for(lambda: "cannot open 'TCPIP::127.0.0.1::1::SOCKET'" in
                   " ".join(m for n, _, m in diags.history if n == "actuator: lifecycle"),
                   30.0, "the configure failure naming the resource in /diagnostics")
    assert act.alive()  # a failed configure leaves the node up, unconfigured
    assert act.stop() == 0
    assert "cannot open 'TCPIP::127.0.0.1::1::SOCKET'" in act.output()
    assert "Traceback" not in act.output()


def test_the_whole_path_emulator_actuator_visa_controller_monitor(spawn_node, probe,
                                                                   emulator):
    """What a user runs (docs/instruments.md): L and M come out of the monitor."""
    metrics = probe.record(HysteresisMetrics, "hysteresis_metrics", METRICS_QOS)
    resource = emulator.resource
    params_file = str(REPO / "config" / "piezo.yaml")
    spawn_node("actuator", "--params-file", params_file,
               params={"driver": "visa", "visa.resource": resource})
    spawn_node("controller", "--params-file", params_file)
    spawn_node("monitor")
    spawn_node("setpoint", params={"kind": "sine", "amplitude": 1.0, "frequency_hz": 1.0})
    probe.wait_for(lambda: len(metrics) >= 4, START_S + 60.0,
                   "four loops measured by the monitor")
    ms = [m.average_measure for m in metrics.items]
    ls = [m.arc_length for m in metrics.items]
    print(f"whole path through the emulator: L {ls}, M {ms}")
    assert all(math.isfinite(v) and v > 0 for v in ms + ls)
    assert all(m.amplitude > 0.5 for m in metrics.items[1:])  # the loop follows the setpoint
    stats = emulator.stats()
    assert stats["commands"] > 2000 and stats["connections"] == 1, stats


def test_a_plug_in_driver_from_the_entry_point_group_runs_in_the_node(
        spawn_node, probe, ros_child_env, tmp_path):
    """A package on the path registering phaser_ros.drivers is driven by name, with its parameters."""
    install_labstage_plugin(tmp_path)
    diags = probe.diagnostics()
    disp = probe.record(StampedScalar, "displacement", CONTROL_QOS, transform=lambda m: m.value)
    applied = probe.record(StampedScalar, "command_applied", CONTROL_QOS,
                           transform=lambda m: m.value)
    pub = probe.publisher(StampedScalar, "command", CONTROL_QOS)
    act = spawn_node("actuator", env=ros_child_env(PYTHONPATH=str(tmp_path)),
                     params={"driver": "labstage", "labstage.gain": 2.5,
                             "diagnostics_period_s": 0.2})
    stream = CommandStream(pub)
    try:
        probe.wait_for(lambda: DRIVE in applied.items[-50:], START_S,
                       "the command applied through the plug-in")
        probe.wait_for(lambda: diags.value("actuator: instrument", "Gain") is not None, 30.0,
                       "the plug-in's status in /diagnostics")
        assert 2.5 * DRIVE in disp.items[-50:]
        assert set(disp.items) <= {0.0, 2.5 * DRIVE}  # the safe command before the first one
        assert diags.value("actuator: instrument", "Gain") == "2.5"
    finally:
        stream.stop()
    assert act.stop() == 0
