"""Tests of phaser_ros.drivers: the interface, the sim and visa drivers, plug-ins.

No ROS here. The visa driver runs over real loopback TCP (and a pseudo-
terminal) against the instrument emulator through PyVISA + pyvisa-py, and
against pyvisa-sim for protocol shapes that need no dynamics (vendor reply
formats, echoes, unparsable replies, silence). Nothing is mocked: the
faults are the emulator's own (control commands).
"""

from __future__ import annotations

import math
import sys
import textwrap
import time

import pytest

from phaser_ros.core.transducer import PRESETS, make_transducer
from phaser_ros.drivers import (
    BUILTIN,
    ENTRY_POINT_GROUP,
    Driver,
    DriverError,
    Sample,
    available_drivers,
    load_driver,
)
from phaser_ros.drivers.sim import SimDriver
from phaser_ros.drivers.visa import NUMBER_REGEX, VisaDriver, decode_termination
from phaser_ros.emulator import EmulatorServer, InstrumentEmulator


def _until(pred, timeout_s: float = 10.0, what: str = "condition"):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.002)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def emulator():
    emu = InstrumentEmulator("piezo", rate_hz=1000.0)
    server = EmulatorServer(emu).start()
    yield emu, server
    server.close()


def _visa(resource: str, **params) -> VisaDriver:
    params.setdefault("timeout_ms", 50.0)
    params.setdefault("wait_us", 1e6)  # the tests wait for each exchange (no timing test)
    d = VisaDriver({"resource": resource, **params}, preset="piezo", rate_hz=1000.0)
    d.open()
    return d


def _run(d: Driver, commands) -> list[Sample | None]:
    return [d.exchange(u) for u in commands]


# --- registry -------------------------------------------------------------------


def test_builtin_drivers_load_and_unknown_is_refused_with_the_list():
    assert {"sim", "visa"} <= set(available_drivers())
    assert load_driver("sim") is SimDriver and load_driver("visa") is VisaDriver
    with pytest.raises(ValueError, match=r"unknown driver 'nosuch'; available: .*sim.*visa"):
        load_driver("nosuch")
    assert set(BUILTIN) == {"sim", "visa"}


def test_a_plug_in_registers_through_the_entry_point_group(tmp_path, monkeypatch):
    """A distribution on sys.path with an entry point in phaser_ros.drivers is found by name."""
    (tmp_path / "labstage.py").write_text(textwrap.dedent("""
        from phaser_ros.drivers import Driver, DriverParam, Sample

        class Stage(Driver):
            name = "labstage"
            PARAMETERS = (DriverParam("gain", 2.0, "output per command"),)

            def exchange(self, command):
                return Sample(command, self.params["gain"] * command)

        NotADriver = object
    """))
    dist = tmp_path / "labstage-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: labstage\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        f"[{ENTRY_POINT_GROUP}]\nlabstage = labstage:Stage\nbroken = labstage:NotADriver\n"
        "missing = labstage_nosuch:X\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "labstage" in available_drivers()
    cls = load_driver("labstage")
    d = cls({"gain": 3.0}, preset="piezo", rate_hz=100.0)
    assert d.exchange(0.5) == Sample(0.5, 1.5)
    with pytest.raises(ValueError, match="not a subclass of phaser_ros.drivers.Driver"):
        load_driver("broken")
    with pytest.raises(ValueError, match="failed to load: ModuleNotFoundError"):
        load_driver("missing")
    with pytest.raises(ValueError, match=r"unknown parameter\(s\) \['gian'\]"):
        cls({"gian": 1.0})
    sys.modules.pop("labstage", None)


# --- sim ---------------------------------------------------------------------------


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_sim_driver_is_the_transducer_stepped_once_per_exchange(preset):
    """Bit for bit the plant the actuator node stepped before drivers existed (seeded noise too)."""
    rate = PRESETS[preset].fs_hz
    d = SimDriver({}, preset=preset, rate_hz=rate, noise_std=1e-3, seed=7)
    ref = make_transducer(preset, fs_hz=rate, noise_std=1e-3, seed=7)
    us = [1.2 * math.sin(2 * math.pi * k / 97) for k in range(500)]
    got = [d.exchange(u) for u in us]
    assert got == [Sample(u, ref.step(u)) for u in us]
    assert d.reset(0.3) is True
    ref.reset(0.3)
    assert d.exchange(0.3).displacement == ref.step(0.3)
    lim = PRESETS[preset].command_limit
    assert d.command_limits == (-lim, lim) and d.fault == ""


def test_sim_driver_refuses_unknown_preset_and_bad_rate():
    with pytest.raises(ValueError, match="unknown preset 'nosuch'"):
        SimDriver({}, preset="nosuch")
    with pytest.raises(ValueError, match="rate_hz must be finite and > 0"):
        SimDriver({}, preset="piezo", rate_hz=math.nan)


# --- visa: parameters ----------------------------------------------------------------


@pytest.mark.parametrize("params, match", [
    ({"resource": " "}, "visa.resource is empty"),
    ({"query": ""}, "visa.query is empty"),
    ({"write_template": "VOLT {volts}"}, "does not format with {value}"),
    ({"reply_regex": "([0-9"}, "is not a regular expression"),
    ({"command_min": 2.0, "command_max": 1.0}, "command_min must be < visa.command_max"),
    ({"command_scale": 0.0}, "command_scale must be finite and non-zero"),
    ({"read_termination": "\\x4"}, "not a valid escaped string"),
    ({"timeot_ms": 3.0}, r"unknown parameter\(s\) \['timeot_ms'\]"),
])
def test_visa_driver_refuses_bad_parameters_naming_them(params, match):
    with pytest.raises(ValueError, match=match):
        VisaDriver(params, preset="piezo")


def test_terminations_by_name_or_escape():
    assert [decode_termination(t) for t in ("LF", "cr", "CRLF", "NONE", "\\r\\n", "\n")] == \
        ["\n", "\r", "\r\n", "", "\r\n", "\n"]


def test_default_limits_are_the_presets_and_explicit_ones_hold():
    assert VisaDriver({}, preset="sma").command_limits == (-10.0, 10.0)
    assert VisaDriver({"command_min": -1.0, "command_max": 2.0}).command_limits == (-1.0, 2.0)


def test_open_reports_an_unreachable_instrument_and_a_bad_backend():
    with pytest.raises(DriverError, match="cannot open 'TCPIP::127.0.0.1::1::SOCKET'"):
        VisaDriver({"resource": "TCPIP::127.0.0.1::1::SOCKET", "open_timeout_ms": 500.0}).open()
    with pytest.raises(DriverError, match="cannot load the PyVISA backend"):
        VisaDriver({"backend": "/nonexistent/file.yaml@sim"}).open()


# --- visa over pyvisa-sim: vendor shapes, no dynamics ---------------------------------

SIM_YAML = """\
spec: "1.1"
devices:
  pi:
    eom:
      TCPIP SOCKET: {q: "\\n", r: "\\n"}
    error: ERR
    dialogues:
      - q: "*IDN?"
        r: "(c)2015 Physik Instrumente (PI) GmbH & Co. KG, E-709, 0, 1.0"
      - q: "SVO 1 1"
    properties:
      target:
        default: 0.0
        getter: {q: "POS? 1", r: "1={:.6f}"}
        setter: {q: "SVA 1 {:.6f}"}
        specs: {type: float}
  thorlabs:
    eom:
      ASRL INSTR: {q: "\\r", r: "\\r"}
    error: CMD_NOT_DEFINED
    dialogues:
      - q: "id?"
        r: "MDT693B"
    properties:
      x:
        default: 0.0
        getter: {q: "xvoltage?", r: "[{:.2f}]"}
        setter: {q: "xvoltage={:.2f}", r: "*"}
        specs: {type: float, min: 0.0, max: 150.0}
  garbled:
    eom:
      TCPIP SOCKET: {q: "\\n", r: "\\n"}
    error: ERR
    dialogues:
      - q: "*IDN?"
        r: "garbled sensor"
      - q: "MEAS:POS?"
        r: "OVERLOAD"
resources:
  TCPIP::10.0.0.1::50000::SOCKET: {device: pi}
  ASRL7::INSTR: {device: thorlabs}
  TCPIP::10.0.0.3::5025::SOCKET: {device: garbled}
"""


@pytest.fixture
def sim_backend(tmp_path):
    path = tmp_path / "instruments.yaml"
    path.write_text(SIM_YAML)
    return f"{path}@sim"


def test_pi_gcs_shape_scaled_both_ways(sim_backend):
    """SVA/POS? with a 'N=value' reply; command and reply scales (um <-> V) applied exactly."""
    d = _visa("TCPIP::10.0.0.1::50000::SOCKET", backend=sim_backend,
              write_template="SVA 1 {value:.6f}", query="POS? 1", reply_regex=r"^1=(\S+)$",
              init_commands="SVO 1 1", command_scale=10.0, command_offset=1.0,
              reply_scale=0.1, reply_offset=-0.1, command_min=-5.0, command_max=5.0)
    try:
        assert d.idn.startswith("(c)2015 Physik Instrumente")
        got = _run(d, [0.5, -0.25, 2.0])
        # the instrument echoes back the target: 10 u + 1, read back as 0.1 r - 0.1 = u
        assert [s.command for s in got] == [0.5, -0.25, 2.0]
        assert [s.displacement for s in got] == pytest.approx([0.5, -0.25, 2.0], abs=1e-12)
        assert d.exchanges == 3 and d.fault == ""
    finally:
        d.close()


def test_thorlabs_shape_with_echo_read_on_a_serial_resource(sim_backend):
    """xvoltage=..., an acknowledgement read after each write (write_reply), '[v]' replies, CR."""
    d = _visa("ASRL7::INSTR", backend=sim_backend, write_template="xvoltage={value:.2f}",
              write_reply=True, query="xvoltage?", reply_regex=r"\[\s*([-+0-9.]+)\]",
              read_termination="CR", write_termination="\\r", idn_query="id?",
              command_min=0.0, command_max=150.0)
    try:
        assert d.idn == "MDT693B"
        got = _run(d, [10.0, 75.5, 150.0])
        assert [s.displacement for s in got] == [10.0, 75.5, 150.0]
    finally:
        d.close()


def test_a_command_beyond_the_instrument_limits_is_never_written(sim_backend):
    d = _visa("TCPIP::10.0.0.1::50000::SOCKET", backend=sim_backend,
              write_template="SVA 1 {value:.6f}", query="POS? 1", reply_regex=r"^1=(\S+)$",
              command_min=-1.0, command_max=1.0)
    try:
        got = _run(d, [0.5, 3.0, -7.0, 0.25])
        # the refused ones wrote the previous command (0.5) again: the readback says so
        assert [s.displacement for s in got] == pytest.approx([0.5, 0.5, 0.5, 0.25])
        assert [s.command for s in got] == [0.5, 0.5, 0.5, 0.25]
        assert d.refused_commands == 2
        ev = d.take_events()
        assert [e.kind for e in ev] == ["refused_command"]
        assert "command 3.0 outside the instrument's limits [-1, 1] not written" in ev[0].message
    finally:
        d.close()


def test_unparsable_replies_are_counted_and_become_a_fault(sim_backend):
    d = _visa("TCPIP::10.0.0.3::5025::SOCKET", backend=sim_backend, write_template="",
              fault_timeout_s=0.01)
    try:
        got = _run(d, [0.1] * 20)
        assert got == [None] * 20
        assert d.unparsable_replies == 20 and d.exchanges == 0
        _until(lambda: d.fault != "", what="the fault")
        assert "no valid reading" in d.fault and "'OVERLOAD'" in d.fault
        kinds = [e.kind for e in d.take_events()]
        assert kinds == ["unparsable_reply"]  # once per failure episode, the rest counted
    finally:
        d.close()


# --- visa against the emulator: TCP and pty -------------------------------------------


@pytest.mark.parametrize("path, single_write", [("tcp", "auto"), ("tcp", "no"), ("pty", "auto")])
def test_samples_through_the_emulator_are_the_plant_stepped_with_the_written_commands(
        emulator, path, single_write):
    emu, server = emulator
    resource = server.resource if path == "tcp" else f"ASRL{server.pty_path}::INSTR"
    # a long reply timeout: this test is about what the samples are, not when they come
    # and each exchange waits for its reply (a newer command would replace one not sent yet)
    d = _visa(resource, write_template="VOLT {value:.6f}", timeout_ms=5000.0, wait_us=1e6,
              single_write=single_write)
    assert d.single_write is (single_write == "auto")
    ref = make_transducer("piezo", fs_hz=1000.0)
    try:
        us = [round(2.0 * math.sin(2 * math.pi * k / 50), 6) for k in range(300)]
        got = [s for s in _run(d, us) if s is not None]
        _until(lambda: d.exchanges == len(us), what="every exchange")
        got += [s for s in [d.exchange(0.0)] if s is not None]  # the last one, if late
        expect = [ref.step(u) for u in us]
        by_cmd = got[: len(us)]
        assert [s.command for s in by_cmd] == us
        assert [s.displacement for s in by_cmd] == pytest.approx(expect, rel=1e-11, abs=1e-12)
        assert d.idn == "phaser_ros,instrument emulator,piezo,0.1"
        assert emu.commands == len(us) + 1 and d.fault == ""
    finally:
        d.close()


def test_garbled_replies_silence_and_a_drop_each_fault_then_recover(emulator):
    """The emulator's faults, injected mid-run: counted, a fault while they last, then back."""
    emu, server = emulator
    d = _visa(server.resource, timeout_ms=20.0, wait_us=2000.0, fault_timeout_s=0.03,
              reconnect_s=0.05, timeouts_to_reconnect=1000)

    faults_seen: list[str] = []

    def run_until(pred, what):
        t_end = time.monotonic() + 30.0
        while time.monotonic() < t_end:
            d.exchange(0.1)
            faults_seen.append(d.fault)
            if pred():
                return
            time.sleep(0.001)
        raise AssertionError(f"timed out waiting for {what}; status {d.status()}")

    def healthy():
        return d.fault == "" and d.exchanges > n0 + 5

    try:
        n0 = d.exchanges
        run_until(healthy, "first readings")
        # 50 garbled replies
        emu.inject("garble 50")
        # (a garbled reply that comes after a reply timeout is drained, not parsed: on a
        # loaded machine the driver may count fewer than the 50 the emulator sent)
        run_until(lambda: emu.garbled == 50 and any("does not parse" in f for f in faults_seen),
                  "50 garbled replies and the fault")
        n0 = d.exchanges
        run_until(healthy, "readings after the garbage")
        assert 10 <= d.unparsable_replies <= 50 == emu.garbled
        # 200 ms of silence
        emu.inject("silence 200")
        run_until(lambda: any("no valid reading" in f for f in faults_seen[-50:]),
                  "the silence fault")
        n0 = d.exchanges
        run_until(healthy, "readings after the silence")
        assert d.reply_timeouts >= 3 and emu.replies_dropped >= 3
        # the connection dropped, refused for 150 ms
        emu.inject("drop 150")
        run_until(lambda: any("connection lost" in f for f in faults_seen[-50:]),
                  "the lost connection")
        n0 = d.exchanges
        run_until(healthy, "readings after reconnection")
        assert d.disconnects == 1 and d.reconnects == 1 and d.reconnect_failures >= 1
        kinds = [e.kind for e in d.take_events()]
        expected = iter(kinds)  # in this order (a loaded machine may add reply timeouts between)
        assert all(k in expected for k in ("unparsable_reply", "readings_back", "reply_timeout",
                                           "readings_back", "disconnected", "reconnected")), kinds
    finally:
        d.close()


def test_consecutive_timeouts_are_taken_as_a_lost_connection(emulator):
    emu, server = emulator
    d = _visa(server.resource, timeout_ms=5.0, wait_us=0.0, timeouts_to_reconnect=3,
              reconnect_s=0.02)
    try:
        emu.inject("stall 300")  # the instrument reads nothing
        t_end = time.monotonic() + 10.0
        while d.disconnects == 0 and time.monotonic() < t_end:
            d.exchange(0.0)
            time.sleep(0.002)
        assert d.disconnects == 1 and "3 reply timeouts in a row" in d.fault + str(
            [e.message for e in d.take_events()])
        _until(lambda: (d.exchange(0.0), d.fault == "")[1], what="recovery after the stall")
    finally:
        d.close()


def test_the_loop_never_waits_longer_than_wait_us_for_a_slow_instrument(emulator):
    """A reply slower than the wait comes one tick later (counted), not by blocking the loop."""
    emu, server = emulator
    emu.set_delay(30.0)  # ms
    d = _visa(server.resource, timeout_ms=200.0, wait_us=1000.0)
    try:
        got = [d.exchange(0.2) for _ in range(3)]
        assert got[0] is None  # 30 ms reply, 1 ms wait
        assert d.late_replies >= 1
        _until(lambda: d.exchanges >= 1, what="the slow reply")
        later = [*got[1:], d.exchange(0.2)]  # it comes at a later tick, not by waiting for it
        assert any(s is not None and s.command == 0.2 for s in later)
    finally:
        d.close()


def test_write_now_writes_the_safe_command_at_shutdown(emulator):
    emu, server = emulator
    d = _visa(server.resource)
    try:
        d.exchange(1.5)
        assert d.write_now(0.0) is True
        _until(lambda: emu.applied == 0.0, what="the safe command at the instrument")
    finally:
        d.close()
    assert NUMBER_REGEX
