"""Tests of the instrument emulator (phaser_ros.emulator): protocol, plant time, faults, CLI.

The protocol is checked line by line on :class:`InstrumentEmulator`; the
servers and the ``phaser-ros emulator`` process over real loopback TCP
sockets and its pseudo-terminal (plain sockets and file descriptors, no
PyVISA: the driver's own tests use PyVISA).
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time

import pytest

from phaser_ros.core.transducer import make_transducer
from phaser_ros.emulator import EmulatorServer, InstrumentEmulator
from phaser_ros.emulator.cli import parse_fault


@pytest.fixture
def emu():
    return InstrumentEmulator("piezo", rate_hz=1000.0)


@pytest.mark.parametrize("set_line, read_line, reply", [
    ("VOLT {u}", "MEAS:POS?", "{y}"),
    ("SOUR:VOLT {u}", "POS?", "{y}"),
    ("xvoltage={u}", "xvoltage?", "[{y}]"),
    ("set,0,{u}", "rd,0", "aw,0,{y}"),
    ("SVA 1 {u}", "POS? 1", "1={y}"),
])
def test_each_vendor_shape_sets_one_sample_and_reads_it_back(emu, set_line, read_line, reply):
    ref = make_transducer("piezo", fs_hz=1000.0)
    for u in (0.5, -1.25, 3.0, 2.5e-1):
        assert emu.handle(set_line.format(u=u)) is None
        y = ref.step(u)
        assert emu.handle(read_line) == reply.format(y=f"{y:.12g}")
        assert emu.handle("VOLT?") == f"{u:.12g}"
    assert emu.commands == 4 and emu.reads == 4


def test_reads_do_not_advance_the_plant_and_rst_resets_it(emu):
    emu.handle("VOLT 2.0")
    first = emu.handle("MEAS:POS?")
    assert [emu.handle("MEAS:POS?") for _ in range(3)] == [first] * 3
    emu.handle("*RST")
    assert emu.handle("VOLT?") == "0"
    assert float(emu.handle("MEAS:POS?")) == pytest.approx(make_transducer("piezo").reset(0.0))


def test_identification_unknown_commands_and_the_error_query(emu):
    assert emu.handle("*IDN?") == "phaser_ros,instrument emulator,piezo,0.1"
    assert emu.handle("FOO 1") is None and emu.unknown == 1
    assert emu.handle("BAR?") == "ERR unknown command"
    assert emu.handle("SYST:ERR?") == '-113,"Undefined header: BAR?"'
    assert emu.handle("SYST:ERR?") == '0,"No error"'
    assert emu.handle("VOLT nan") is None and emu.commands == 0  # not a number: not applied
    assert emu.handle("   ") is None


@pytest.mark.parametrize("line, match", [
    ("silence", "ERR unknown control command"), ("garble x", "arguments must be numbers"),
    ("stall -5", "finite and >= 0"), ("delay inf", "finite and >= 0"),
    ("garble 1.5", "ERR unknown control command"), ("explode 3", "known: delay MS"),
])
def test_bad_control_commands_are_refused_with_a_reason(emu, line, match):
    assert match in emu.inject(line)
    assert emu.faults == []


def test_faults_change_the_replies_as_documented(emu):
    assert emu.inject("garble 2").startswith("ok ")
    out = [emu.outgoing("1.0") for _ in range(3)]
    assert out[2] == "1.0" and all(not any(c.isdigit() for c in o) for o in out[:2])
    emu.inject("silence 50")
    assert emu.outgoing("1.0") is None and emu.replies_dropped == 1
    emu.handle("VOLT 1.0")  # set commands still applied while silent
    assert emu.commands == 1
    emu.inject("clear")
    assert emu.outgoing("1.0") == "1.0"
    emu.inject("delay 2 1")
    assert all(0.002 <= emu.reply_delay() <= 0.003 for _ in range(50))
    stats = json.loads(emu.inject("stats?"))
    assert stats["garbled"] == 2 and [f[1] for f in stats["faults"]] == [
        "garble 2", "silence 50", "clear", "delay 2 1"]
    hist = json.loads(emu.inject(f"history? {stats['faults'][0][0]}"))
    assert [u for _, u in hist] == [1.0]


def test_bad_construction_is_refused():
    with pytest.raises(ValueError, match="unknown preset 'x'"):
        InstrumentEmulator("x")
    with pytest.raises(ValueError, match="delay and jitter must be finite"):
        InstrumentEmulator(delay_ms=-1.0)


def _lines(sock: socket.socket, n: int, timeout_s: float = 5.0) -> list[str]:
    buf = b""
    t_end = time.monotonic() + timeout_s
    while buf.count(b"\n") < n and time.monotonic() < t_end:
        r, _, _ = select.select([sock], [], [], 0.1)
        if r:
            chunk = sock.recv(4096)
            if not chunk:
                break
            buf += chunk
    return buf.decode().splitlines()


def test_tcp_pty_and_control_socket_serve_one_plant(emu):
    server = EmulatorServer(emu).start()
    try:
        with socket.create_connection((server.host, server.port), timeout=5) as s, \
                socket.create_connection((server.host, server.control_port), timeout=5) as c:
            s.sendall(b"VOLT 1.5\r\nMEAS:POS?\n*IDN?\n")
            y, idn = _lines(s, 2)
            assert idn.startswith("phaser_ros,instrument emulator")
            fd = os.open(server.pty_path, os.O_RDWR | os.O_NOCTTY)
            try:
                os.write(fd, b"VOLT?\n")
                r, _, _ = select.select([fd], [], [], 5.0)
                assert r and os.read(fd, 100).strip() == b"1.5"  # the same plant behind both
            finally:
                os.close(fd)
            c.sendall(b"drop 100\n")
            assert _lines(c, 1)[0].startswith("ok ")
            assert _lines(s, 1) == []  # the instrument connection was closed
        with socket.create_connection((server.host, server.port), timeout=5) as s:
            assert _lines(s, 1, timeout_s=1.0) == []  # refused while the drop lasts
        time.sleep(0.15)
        with socket.create_connection((server.host, server.port), timeout=5) as s:
            s.sendall(b"VOLT?\n")
            assert _lines(s, 1) == ["1.5"]
        assert emu.drops == 1 and emu.connections == 2
    finally:
        server.close()


def test_the_cli_process_schedules_faults_and_exits_cleanly_on_sigterm():
    cmd = [sys.executable, "-m", "phaser_ros.emulator.cli", "--port", "0", "--no-pty",
           "--fault", "0.3:garble 3", "--stats"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        assert first.startswith("emulator: instrument TCPIP::127.0.0.1::"), first
        port = int(first.split("::")[2])
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            time.sleep(0.5)
            s.sendall(b"MEAS:POS?\n" * 4)
            replies = _lines(s, 4)
        assert sum(not any(ch.isdigit() for ch in r) for r in replies) == 3
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        stats = json.loads(out.strip().splitlines()[-1])
        assert stats["garbled"] == 3 and stats["reads"] == 4
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("args, match", [
    (["--fault", "soon:garble 3"], "expected SECONDS:COMMAND"),
    (["--fault", "1:explode"], "unknown fault"),
    (["--delay-ms", "-1"], "delay and jitter must be finite"),
])
def test_the_cli_refuses_bad_options(args, match):
    proc = subprocess.run([sys.executable, "-m", "phaser_ros.emulator.cli", "--port", "0",
                           "--no-pty", *args], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and match in proc.stderr


def test_parse_fault():
    assert parse_fault("5:silence 200") == (5.0, "silence 200")
    assert math.isfinite(parse_fault("0:drop")[0])
