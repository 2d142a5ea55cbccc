"""An instrument emulator: the simulated transducer behind an amplifier-like ASCII protocol.

:class:`InstrumentEmulator` holds a :mod:`phaser_ros.core.transducer`
preset and answers text lines (one command a line, ``\\n`` or ``\\r\\n``
terminated) the way a piezo amplifier with a position readout does; the
servers (:class:`EmulatorServer`) put it behind a TCP socket (reachable by
PyVISA as ``TCPIP::127.0.0.1::<port>::SOCKET``), a pseudo-terminal
(``ASRL<pty path>::INSTR``) and a control socket for fault injection.

Command set (several vendors' shapes are accepted at once; ``<v>`` a
decimal number)

=============================  =====================  ===========================
set the command (volts)        read the position      reply to the read
=============================  =====================  ===========================
``VOLT <v>`` (SCPI)            ``MEAS:POS?``          ``<y>``
``xvoltage=<v>`` (Thorlabs)    ``xvoltage?``          ``[<y>]``
``set,<ch>,<v>`` (pz. jena)    ``rd,<ch>``            ``aw,<ch>,<y>``
``SVA <axis> <v>`` (PI GCS)    ``POS? <axis>``        ``<axis>=<y>``
=============================  =====================  ===========================

plus ``*IDN?`` (``phaser_ros,instrument emulator,<preset>,<version>``),
``*RST`` (the plant back to its initial hysteresis state at command 0),
``VOLT?`` (the applied command) and ``SYST:ERR?`` (the last unknown command,
``0,"No error"`` if none). A set command has no reply; an unknown command is
counted and, if it ends in ``?``, answered ``ERR unknown command``.

Plant time: the plant is discretised at ``rate_hz`` and stepped once per set
command, so one set command is one sample at the actuator's rate. A read
returns the output after the last set command. The plant's input sequence is
then exactly the sequence of commands the driver wrote: closed-loop results
through the emulator compare with the ``sim`` driver's sample for sample,
and a late or lost exchange shows as what it is (a sample the controller did
not get), not as plant time running on. (Stepping by wall clock would make
the plant's input depend on the emulator's own scheduling too.)

Faults (:meth:`InstrumentEmulator.inject`, at run time from the control
socket or a schedule): ``delay <ms> [<jitter ms>]`` before each reply
(uniform jitter in ``[0, jitter]``), ``silence <ms>`` (replies dropped, set
commands still applied: a hung readout), ``stall <ms>`` (nothing read: the
instrument hangs), ``garble <n>`` (the next ``n`` replies are garbage without
a digit), ``drop [<ms>]`` (every client connection closed, new ones refused
for ``ms``).
"""

from __future__ import annotations

import json
import math
import os
import random
import re
import select
import socket
import threading
import time
import tty
from collections import deque

from phaser_ros.core.transducer import PRESETS, make_transducer

__all__ = ["InstrumentEmulator", "EmulatorServer", "VERSION", "FAULTS"]

VERSION = "0.1"
FAULTS = ("delay", "silence", "stall", "garble", "drop")

_NUM = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)"
_SETS = (
    re.compile(rf"^(?:SOUR(?:CE)?:)?VOLT(?:AGE)?\s+{_NUM}$", re.I),
    re.compile(rf"^xvoltage\s*=\s*{_NUM}$", re.I),
    re.compile(rf"^set\s*,\s*\d+\s*,\s*{_NUM}$", re.I),
    re.compile(rf"^SVA\s+\S+\s+{_NUM}$"),
)
_READS = (
    (re.compile(r"^(?:MEAS(?:URE)?:)?POS(?:ITION)?\?$", re.I), "{y:.12g}"),
    (re.compile(r"^xvoltage\?$", re.I), "[{y:.12g}]"),
    (re.compile(r"^rd\s*,\s*(\d+)$", re.I), "aw,{0},{y:.12g}"),
    (re.compile(r"^POS\?\s+(\S+)$"), "{0}={y:.12g}"),
)


class InstrumentEmulator:
    """The emulated instrument: a transducer preset behind ASCII commands (see the module).

    Parameters
    ----------
    preset : str
        :data:`phaser_ros.core.transducer.PRESETS` name.
    rate_hz : float, optional
        Sampling rate of the plant (Hz): one set command is one sample;
        default the preset's rate.
    noise_std : float
        Sensor noise standard deviation (output units).
    seed : int or None
        Noise seed.
    delay_ms, jitter_ms : float
        Reply delay and its uniform jitter (ms).
    history : int
        Applied commands kept for ``history?`` (time, command).
    """

    def __init__(self, preset: str = "piezo", rate_hz: float | None = None,
                 noise_std: float = 0.0, seed: int | None = None, delay_ms: float = 0.0,
                 jitter_ms: float = 0.0, history: int = 200_000) -> None:
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; presets: {', '.join(sorted(PRESETS))}")
        self.preset = preset
        self.rate_hz = float(rate_hz or PRESETS[preset].fs_hz)
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
        self.plant = make_transducer(preset, fs_hz=self.rate_hz, noise_std=noise_std, seed=seed)
        self.lock = threading.Lock()
        self.rng = random.Random(seed)
        self.delay_s = 0.0
        self.jitter_s = 0.0
        self.set_delay(delay_ms, jitter_ms)
        self.silence_until = 0.0
        self.stall_until = 0.0
        self.refuse_until = 0.0
        self.garble_left = 0
        self.drop_generation = 0  # bumped by a drop: connection handlers close
        self.applied = 0.0
        self.y = self.plant.reset(0.0)
        self.commands = 0
        self.reads = 0
        self.replies = 0
        self.replies_dropped = 0
        self.garbled = 0
        self.unknown = 0
        self.drops = 0
        self.connections = 0
        self.last_error = ""
        self.history: deque[tuple[float, float]] = deque(maxlen=history)
        self.faults: list[tuple[float, str]] = []  # (monotonic t, text) of injected faults

    def set_delay(self, delay_ms: float, jitter_ms: float = 0.0) -> None:
        d, j = float(delay_ms), float(jitter_ms)
        if not (math.isfinite(d) and math.isfinite(j) and d >= 0.0 and j >= 0.0):
            raise ValueError(f"delay and jitter must be finite and >= 0 ms, got {delay_ms!r}, "
                             f"{jitter_ms!r}")
        self.delay_s, self.jitter_s = d * 1e-3, j * 1e-3

    # -------------------------------------------------------------- protocol
    def handle(self, line: str) -> str | None:
        """Apply one command line; the reply text (no termination) or None."""
        text = line.strip()
        if not text:
            return None
        for rx in _SETS:
            m = rx.match(text)
            if m:
                u = float(m.group(1))
                if not math.isfinite(u):
                    self._unknown(text)
                    return None
                with self.lock:
                    self.y = self.plant.step(u)
                    self.applied = u
                    self.commands += 1
                    self.history.append((time.monotonic(), u))
                return None
        for rx, fmt in _READS:
            m = rx.match(text)
            if m:
                with self.lock:
                    self.reads += 1
                    return fmt.format(*m.groups(), y=self.y)
        upper = text.upper()
        if upper == "*IDN?":
            return f"phaser_ros,instrument emulator,{self.preset},{VERSION}"
        if upper == "*RST":
            with self.lock:
                self.y = self.plant.reset(0.0)
                self.applied = 0.0
            return None
        if upper in ("VOLT?", "VOLTAGE?", "SOUR:VOLT?"):
            with self.lock:
                return f"{self.applied:.12g}"
        if upper in ("SYST:ERR?", "SYSTEM:ERROR?"):
            err, self.last_error = self.last_error, ""
            return f'-113,"Undefined header: {err}"' if err else '0,"No error"'
        self._unknown(text)
        return "ERR unknown command" if text.endswith("?") else None

    def _unknown(self, text: str) -> None:
        self.unknown += 1
        self.last_error = text[:80]

    def outgoing(self, reply: str) -> str | None:
        """The reply as the faults make it: None (silenced), garbage, or as is."""
        now = time.monotonic()
        if now < self.silence_until:
            self.replies_dropped += 1
            return None
        if self.garble_left > 0:
            self.garble_left -= 1
            self.garbled += 1
            return "#%&?!garbled reply" + "x" * self.rng.randrange(0, 8)
        self.replies += 1
        return reply

    def reply_delay(self) -> float:
        """Seconds to wait before this reply (delay + uniform jitter)."""
        if self.jitter_s:
            return self.delay_s + self.rng.uniform(0.0, self.jitter_s)
        return self.delay_s

    # ---------------------------------------------------------------- faults
    def inject(self, text: str) -> str:
        """Apply a fault or control line (``silence 200``, ``stats?``...); the reply line."""
        parts = text.split()
        if not parts:
            return "ERR empty control command"
        kind, args = parts[0].lower(), parts[1:]
        now = time.monotonic()
        try:
            nums = [float(a) for a in args]
        except ValueError:
            return f"ERR {kind}: arguments must be numbers, got {args!r}"
        if any(not math.isfinite(v) or v < 0 for v in nums):
            return f"ERR {kind}: arguments must be finite and >= 0, got {args!r}"
        if kind == "stats?":
            return json.dumps(self.stats())
        if kind == "history?":
            since = nums[0] if nums else 0.0
            with self.lock:
                rows = [(t, u) for t, u in self.history if t >= since]
            return json.dumps(rows)
        if kind == "delay" and 1 <= len(nums) <= 2:
            self.set_delay(*nums)
        elif kind == "silence" and len(nums) == 1:
            self.silence_until = now + nums[0] * 1e-3
        elif kind == "stall" and len(nums) == 1:
            self.stall_until = now + nums[0] * 1e-3
        elif kind == "garble" and len(nums) == 1 and nums[0] == int(nums[0]):
            self.garble_left = int(nums[0])
        elif kind == "drop" and len(nums) <= 1:
            self.refuse_until = now + (nums[0] * 1e-3 if nums else 0.0)
            self.drops += 1
            self.drop_generation += 1
        elif kind == "clear":
            self.silence_until = self.stall_until = self.refuse_until = 0.0
            self.garble_left = 0
        else:
            return (f"ERR unknown control command {text!r}; known: delay MS [JITTER_MS], "
                    "silence MS, stall MS, garble N, drop [MS], clear, stats?, history? [SINCE_S]")
        self.faults.append((now, text))
        return f"ok {now:.6f} {text}"

    def stats(self) -> dict:
        """Counters and the applied command (JSON-able)."""
        with self.lock:
            return {"preset": self.preset, "rate_hz": self.rate_hz, "commands": self.commands,
                    "reads": self.reads, "replies": self.replies,
                    "replies_dropped": self.replies_dropped, "garbled": self.garbled,
                    "unknown": self.unknown, "drops": self.drops,
                    "connections": self.connections, "applied": self.applied,
                    "displacement": self.y, "monotonic": time.monotonic(),
                    "faults": [[t, f] for t, f in self.faults]}


class _Conn:
    """Line-oriented reading and writing on a socket or a pty file descriptor."""

    def __init__(self, emu: InstrumentEmulator, fd_read, fd_write, closer) -> None:
        self.emu = emu
        self.read = fd_read
        self.write = fd_write
        self.close = closer

    def serve(self, stop: threading.Event, fileno: int, is_socket: bool) -> None:
        emu = self.emu
        buf = b""
        generation = emu.drop_generation
        try:
            while not stop.is_set():
                if is_socket and emu.drop_generation != generation:
                    return
                now = time.monotonic()
                if now < emu.stall_until:
                    time.sleep(min(emu.stall_until - now, 0.01))
                    continue
                r, _, _ = select.select([fileno], [], [], 0.05)
                if not r:
                    continue
                try:
                    data = self.read(4096)
                except OSError:
                    return
                if not data:
                    if is_socket:
                        return
                    time.sleep(0.01)  # pty: no writer yet
                    continue
                buf += data
                while b"\n" in buf or b"\r" in buf:
                    if is_socket and emu.drop_generation != generation:
                        return
                    cut = min(i for i in (buf.find(b"\n"), buf.find(b"\r")) if i >= 0)
                    line, buf = buf[:cut], buf[cut + 1:]
                    if not line.strip():
                        continue
                    reply = emu.handle(line.decode("ascii", "replace"))
                    if reply is None:
                        continue
                    delay = emu.reply_delay()
                    if delay:
                        time.sleep(delay)
                    reply = emu.outgoing(reply)
                    if reply is None:
                        continue
                    try:
                        self.write((reply + "\n").encode("ascii", "replace"))
                    except OSError:
                        return
                if len(buf) > 65536:
                    buf = b""  # a line that never ends: drop it rather than grow
        finally:
            self.close()


class EmulatorServer:
    """Serve an :class:`InstrumentEmulator` on TCP, a pseudo-terminal and a control socket.

    Parameters
    ----------
    emulator : InstrumentEmulator
    host : str
        Address to listen on (a loopback address by default).
    port : int
        Instrument TCP port; 0 = a free one (see :attr:`port`).
    control_port : int
        Control (fault injection) TCP port; 0 = a free one, -1 = none.
    pty : bool
        Also serve a pseudo-terminal (:attr:`pty_path`).
    """

    def __init__(self, emulator: InstrumentEmulator, host: str = "127.0.0.1", port: int = 0,
                 control_port: int = 0, pty: bool = True) -> None:
        self.emu = emulator
        self.stop_event = threading.Event()
        self._threads: list[threading.Thread] = []
        self.sock = socket.create_server((host, port))
        self.host, self.port = host, self.sock.getsockname()[1]
        self.control_sock = None
        self.control_port = -1
        if control_port >= 0:
            self.control_sock = socket.create_server((host, control_port))
            self.control_port = self.control_sock.getsockname()[1]
        self.pty_path = ""
        self._pty_fds: tuple[int, int] | None = None
        if pty:
            master, slave = os.openpty()
            tty.setraw(slave)
            self._pty_fds = (master, slave)
            self.pty_path = os.ttyname(slave)

    @property
    def resource(self) -> str:
        """The PyVISA resource name of the TCP instrument."""
        return f"TCPIP::{self.host}::{self.port}::SOCKET"

    def start(self) -> "EmulatorServer":
        self._spawn(self._accept_loop, self.sock, self._serve_instrument)
        if self.control_sock is not None:
            self._spawn(self._accept_loop, self.control_sock, self._serve_control)
        if self._pty_fds is not None:
            master = self._pty_fds[0]
            conn = _Conn(self.emu, lambda n: os.read(master, n), lambda b: os.write(master, b),
                         lambda: None)
            self._spawn(conn.serve, self.stop_event, master, False)
        return self

    def _spawn(self, fn, *args) -> None:
        t = threading.Thread(target=fn, args=args, daemon=True)
        t.start()
        self._threads.append(t)

    def _accept_loop(self, server: socket.socket, handler) -> None:
        server.settimeout(0.1)
        while not self.stop_event.is_set():
            try:
                client, _ = server.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                return
            self._spawn(handler, client)

    def _serve_instrument(self, client: socket.socket) -> None:
        emu = self.emu
        if time.monotonic() < emu.refuse_until:
            client.close()
            return
        emu.connections += 1
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        def close():
            try:
                client.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            client.close()

        _Conn(emu, client.recv, client.sendall, close).serve(self.stop_event, client.fileno(), True)

    def _serve_control(self, client: socket.socket) -> None:
        with client:
            f = client.makefile("rw", encoding="ascii", newline="\n")
            for line in f:
                if self.stop_event.is_set():
                    return
                if not line.strip():
                    continue
                try:
                    f.write(self.emu.inject(line.strip()) + "\n")
                    f.flush()
                except OSError:
                    return

    def run_schedule(self, schedule: list[tuple[float, str]], t0: float | None = None) -> None:
        """Inject each ``(seconds after t0, control line)`` at its time, on a thread."""
        base = time.monotonic() if t0 is None else t0

        def run():
            for at, text in sorted(schedule):
                while not self.stop_event.is_set() and time.monotonic() < base + at:
                    self.stop_event.wait(min(0.05, base + at - time.monotonic()))
                if self.stop_event.is_set():
                    return
                self.emu.inject(text)

        self._spawn(run)

    def close(self) -> None:
        self.stop_event.set()
        for s in (self.sock, self.control_sock):
            if s is not None:
                s.close()
        for t in self._threads:
            t.join(timeout=1.0)
        if self._pty_fds is not None:
            for fd in self._pty_fds:
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._pty_fds = None
