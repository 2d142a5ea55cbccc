"""The ``visa`` driver: an instrument reached through PyVISA (``pyvisa-py`` by default).

One exchange per loop tick: write the command with :attr:`write_template`,
optionally read and discard one reply (instruments that echo or
acknowledge), then send :attr:`query` and parse its reply with
``reply_regex``. The exchange runs on the driver's own I/O thread; the
node's loop hands it the tick's command and waits for its result at most
``wait_us`` (the loop never blocks on the instrument longer than that: a
reply later than the wait is returned at the next tick, counted).

Faults, each counted and reported (:meth:`VisaDriver.take_events`), never
raised into the loop:

* reply timeout (``timeout_ms``): the sample is lost; after a timeout the
  input is drained, so a late reply is not taken for the next one;
* a reply ``reply_regex`` does not match, or not a finite number: lost;
* a closed connection (a write fails, or ``timeouts_to_reconnect``
  consecutive reply timeouts, or the peer closed the socket): the resource is
  closed and reopened every ``reconnect_s`` until it answers again.

:attr:`VisaDriver.fault` is non-empty while no valid reading came for
``fault_timeout_s`` or the connection is down; the actuator node then
applies its ``safe_command`` (written to the instrument as soon as it
accepts writes again) and reports ERROR. Commands outside ``[command_min,
command_max]`` are never written: the previous command is written again
instead (counted, reported).

Instrument value and units: the template receives ``value = command_scale
* command + command_offset`` (e.g. volts); the displacement is
``reply_scale * parsed + reply_offset`` (output units).
"""

from __future__ import annotations

import codecs
import math
import os
import re
import socket
import threading
import time
from collections import deque
from typing import Any, Mapping

from .base import ERROR, INFO, WARN, Driver, DriverError, DriverParam, Sample

__all__ = ["VisaDriver", "decode_termination", "NUMBER_REGEX"]

#: the default ``reply_regex``: the first decimal number in the reply
NUMBER_REGEX = r"([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)"

_TERMINATIONS = {"": "", "LF": "\n", "CR": "\r", "CRLF": "\r\n", "NONE": ""}


def decode_termination(text: str) -> str:
    """``"LF"``, ``"CR"``, ``"CRLF"``, ``"NONE"`` or a backslash-escaped string -> the characters.

    >>> decode_termination("CRLF") == "\\r\\n" and decode_termination("\\\\n") == "\\n"
    True
    """
    if text.upper() in _TERMINATIONS:
        return _TERMINATIONS[text.upper()]
    try:
        return codecs.decode(text, "unicode_escape")
    except UnicodeDecodeError as exc:
        raise ValueError(f"termination {text!r} is not a valid escaped string: {exc}") from None


def _short(text: str | bytes, n: int = 60) -> str:
    s = repr(text)
    return s if len(s) <= n else s[: n - 3] + "..."


def _percentile(values, q: float) -> float:
    """The ``q``-th percentile (nearest rank) of ``values``; NaN if empty."""
    v = sorted(values)
    if not v:
        return math.nan
    return float(v[min(len(v) - 1, int(round(q / 100.0 * (len(v) - 1))))])


class VisaDriver(Driver):
    """Instrument over PyVISA (see the module docstring)."""

    name = "visa"
    PARAMETERS = (
        DriverParam("resource", "TCPIP::127.0.0.1::5025::SOCKET",
                    "VISA resource name: TCPIP::host::port::SOCKET, ASRL/dev/ttyUSB0::INSTR, "
                    "USB0::...::INSTR"),
        DriverParam("backend", "@py",
                    "PyVISA backend: '@py' (pyvisa-py), '@ivi' (a vendor VISA), "
                    "'file.yaml@sim' (pyvisa-sim)"),
        DriverParam("write_template", "VOLT {value:.6f}",
                    "command written each tick, str.format with value = command_scale * "
                    "command + command_offset; empty = none"),
        DriverParam("write_reply", False,
                    "read and discard one reply after each write (instruments that echo or "
                    "acknowledge a set command)"),
        DriverParam("query", "MEAS:POS?", "position query sent after the write each tick"),
        DriverParam("single_write", "auto",
                    "send the set command and the query in one write (one system call, one "
                    "wake-up of the instrument): 'auto' = on stream resources (::SOCKET, ASRL) "
                    "of a real backend, never with write_reply", choices=("auto", "yes", "no")),
        DriverParam("reply_regex", NUMBER_REGEX,
                    "regular expression searched in the reply; its first group (or the whole "
                    "match) is the reading"),
        DriverParam("read_termination", "LF", "LF, CR, CRLF, NONE or an escaped string"),
        DriverParam("write_termination", "LF", "LF, CR, CRLF, NONE or an escaped string"),
        DriverParam("baud_rate", 0, "serial (ASRL) baud rate; 0 = the backend's default",
                    range=(0, 10_000_000)),
        DriverParam("timeout_ms", 20.0, "reply timeout of each read", units="ms",
                    range=(1.0, 60000.0)),
        DriverParam("open_timeout_ms", 1000.0, "timeout to open the resource", units="ms",
                    range=(1.0, 60000.0)),
        DriverParam("idn_query", "*IDN?",
                    "identification query asked on each (re)connection, logged; empty = none"),
        DriverParam("init_commands", "",
                    "commands written on each (re)connection, separated by ';;' (e.g. 'SVO 1 1' "
                    "for a PI servo); empty = none"),
        DriverParam("command_min", 0.0,
                    "lowest command written (input units); command_min = command_max = 0: the "
                    "preset's driver limit", units="input units", range=(-1e9, 1e9)),
        DriverParam("command_max", 0.0, "highest command written (input units)",
                    units="input units", range=(-1e9, 1e9)),
        DriverParam("command_scale", 1.0, "instrument value per command unit",
                    range=(-1e9, 1e9)),
        DriverParam("command_offset", 0.0, "instrument value at command 0", range=(-1e9, 1e9)),
        DriverParam("reply_scale", 1.0, "output units per reply unit", range=(-1e9, 1e9)),
        DriverParam("reply_offset", 0.0, "output at reply 0", units="output units",
                    range=(-1e9, 1e9)),
        DriverParam("wait_us", 500.0,
                    "how long the loop waits for this tick's exchange before publishing the "
                    "previous one (bounded: the loop never waits longer)", units="us",
                    range=(0.0, 1e6)),
        DriverParam("fault_timeout_s", 0.06,
                    "a request without a valid reading for this long = instrument fault: the "
                    "node applies its safe command until readings return", units="s",
                    range=(0.001, 60.0)),
        DriverParam("failures_to_fault", 10,
                    "this many failed exchanges in a row (reply timeouts, unparsable replies) "
                    "= instrument fault, even within fault_timeout_s", range=(1, 1_000_000)),
        DriverParam("timeouts_to_reconnect", 10,
                    "consecutive reply timeouts taken as a lost connection (reopened)",
                    range=(1, 1_000_000)),
        DriverParam("reconnect_s", 0.2, "pause between reconnection attempts", units="s",
                    range=(0.001, 60.0)),
    )

    def __init__(self, params: Mapping[str, Any] | None = None, **kwargs) -> None:
        super().__init__(params or {}, **kwargs)
        p = self.params
        self.resource = str(p["resource"]).strip()
        if not self.resource:
            raise ValueError("visa.resource is empty: give a VISA resource name, e.g. "
                             "TCPIP::192.168.1.20::5025::SOCKET")
        self.backend = str(p["backend"])
        self.write_template = str(p["write_template"])
        self.write_reply = bool(p["write_reply"])
        self.query_text = str(p["query"])
        mode = str(p["single_write"])
        if mode not in ("auto", "yes", "no"):
            raise ValueError(f"visa.single_write must be auto, yes or no, got {mode!r}")
        stream = (self.resource.upper().endswith("::SOCKET")
                  or self.resource.upper().startswith("ASRL"))
        self.single_write = (not self.write_reply and bool(self.write_template)
                             and (mode == "yes" or (mode == "auto" and stream
                                                    and "@sim" not in self.backend)))
        if not self.query_text:
            raise ValueError("visa.query is empty: the driver needs a position query")
        if self.write_template:
            try:
                self.write_template.format(value=1.25)
            except (KeyError, IndexError, ValueError) as exc:
                raise ValueError(f"visa.write_template {self.write_template!r} does not format "
                                 f"with {{value}}: {exc!r}") from None
        try:
            self.regex = re.compile(str(p["reply_regex"]))
        except re.error as exc:
            raise ValueError(f"visa.reply_regex {p['reply_regex']!r} is not a regular "
                             f"expression: {exc}") from None
        self.read_termination = decode_termination(str(p["read_termination"]))
        self.write_termination = decode_termination(str(p["write_termination"]))
        self.timeout_ms = float(p["timeout_ms"])
        self.open_timeout_ms = float(p["open_timeout_ms"])
        self.idn_query = str(p["idn_query"])
        self.init_commands = [c for c in str(p["init_commands"]).split(";;") if c.strip()]
        lo, hi = float(p["command_min"]), float(p["command_max"])
        if lo == 0.0 and hi == 0.0:
            from phaser_ros.core.transducer import PRESETS

            lim = PRESETS[self.preset].command_limit if self.preset in PRESETS else math.inf
            lo, hi = -lim, lim
        if not lo < hi:
            raise ValueError(f"visa.command_min must be < visa.command_max, got {lo!r}, {hi!r}")
        self._limits = (lo, hi)
        self.cscale, self.coffset = float(p["command_scale"]), float(p["command_offset"])
        self.rscale, self.roffset = float(p["reply_scale"]), float(p["reply_offset"])
        for name, v in (("command_scale", self.cscale), ("reply_scale", self.rscale)):
            if v == 0.0 or not math.isfinite(v):
                raise ValueError(f"visa.{name} must be finite and non-zero, got {v!r}")
        self.wait_s = float(p["wait_us"]) * 1e-6
        self.fault_timeout_s = float(p["fault_timeout_s"])
        self.timeouts_to_reconnect = int(p["timeouts_to_reconnect"])
        self.failures_to_fault = int(p["failures_to_fault"])
        self._failed_in_row = 0
        self.reconnect_s = float(p["reconnect_s"])
        self.baud_rate = int(p["baud_rate"])

        self._rm = None
        self._inst = None
        self._cond = threading.Condition()
        self._slot: tuple[int, float] = (0, math.nan)  # (seq, command) for the I/O thread
        self._done = 0  # seq of the last finished exchange (good or failed)
        self._result: tuple[int, float, float] | None = None  # newest good (seq, u, y)
        self._returned = 0  # seq of the last sample exchange() returned
        self._seq = 0
        self._stop = False
        self._thread: threading.Thread | None = None
        self._connected = False
        self._conn_reason = "not opened"
        self._last_ok = 0.0
        self._pending_since: float | None = None  # oldest request not answered yet (monotonic)
        self._last_failure = ""
        self._in_failure = False
        self._awaiting_reading = False
        self._failure_t0 = 0.0
        self._failure_counts = {"reply timeouts": 0, "unparsable replies": 0}
        self._consecutive_timeouts = 0
        self._last_written = math.nan
        self.idn = ""
        #: counters (read by status(); written by one thread each)
        self.exchanges = 0
        self.reply_timeouts = 0
        self.unparsable_replies = 0
        self.disconnects = 0
        self.reconnects = 0
        self.reconnect_failures = 0
        self.refused_commands = 0
        self.late_replies = 0
        self.ticks_without_sample = 0
        self.last_reply = ""
        #: durations of the last completed exchanges, write to parsed reply (us; I/O thread)
        self.exchange_us: deque[float] = deque(maxlen=2000)

    # --------------------------------------------------------------- interface
    @property
    def command_limits(self) -> tuple[float, float]:
        return self._limits

    def open(self) -> None:
        """Open the resource, ask ``idn_query``, start the I/O thread; DriverError if it fails."""
        try:
            import pyvisa
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise DriverError(f"the visa driver needs PyVISA (pip install pyvisa pyvisa-py): "
                              f"{exc}") from None
        self._pyvisa = pyvisa
        if self.backend.strip() in ("@py", "py"):
            try:
                import pyvisa_py  # noqa: F401 - the backend '@py' names
            except ImportError as exc:  # pragma: no cover - a dependency of the package
                raise DriverError(f"backend '@py' needs pyvisa-py (pip install pyvisa-py): "
                                  f"{exc}") from None
        try:
            self._rm = pyvisa.ResourceManager(self.backend)
        except Exception as exc:  # noqa: BLE001 - any backend failure, reported with its cause
            raise DriverError(f"cannot load the PyVISA backend {self.backend!r}: {exc}") from None
        try:
            self._connect()
        except Exception as exc:  # noqa: BLE001
            raise DriverError(f"cannot open {self.resource!r}: {exc}") from None
        self._last_ok = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="visa-io", daemon=True)
        self._thread.start()

    def exchange(self, command: float) -> Sample | None:
        lo, hi = self._limits
        if not lo <= command <= hi:
            self.refused_commands += 1
            if self.refused_commands == 1 or self.refused_commands % 1000 == 0:
                self.event(ERROR, "refused_command",
                           f"command {command!r} outside the instrument's limits [{lo:g}, {hi:g}]"
                           f" not written; the previous one written again "
                           f"({self.refused_commands} refused so far)")
            command = self._last_written
            if not math.isfinite(command):
                command = None
        cond = self._cond
        with cond:
            if command is not None:
                if self._pending_since is None:
                    self._pending_since = time.monotonic()
                self._seq += 1
                seq = self._seq
                self._slot = (seq, command)
                cond.notify_all()
                if self.wait_s > 0.0 and self._connected:
                    deadline = time.monotonic() + self.wait_s
                    while self._done < seq:
                        left = deadline - time.monotonic()
                        if left <= 0.0:
                            self.late_replies += 1
                            break
                        cond.wait(left)
            res = self._result
        if res is None or res[0] <= self._returned:
            self.ticks_without_sample += 1
            return None
        self._returned = res[0]
        return Sample(res[1], res[2])

    @property
    def fault(self) -> str:
        if not self._connected:
            return f"instrument connection lost ({self._conn_reason}); reconnecting"
        if self._awaiting_reading:
            return "instrument reconnected; waiting for its first valid reading"
        # quiet: how long the oldest request not answered yet has waited (a loop that asks
        # nothing -- a stall, a pause -- does not make the instrument faulty)
        since = self._pending_since
        quiet = 0.0 if since is None else time.monotonic() - since
        if quiet > self.fault_timeout_s or self._failed_in_row >= self.failures_to_fault:
            return (f"no valid reading for {quiet:.3f} s ({self._failed_in_row} failed exchanges)"
                    + (f" (last: {self._last_failure})" if self._last_failure else ""))
        return ""

    def status(self) -> dict[str, Any]:
        return {
            "Driver": "visa",
            "Resource": self.resource,
            "Identification": self.idn,
            "Connected": self._connected,
            "Exchanges": self.exchanges,
            "Reply timeouts": self.reply_timeouts,
            "Unparsable replies": self.unparsable_replies,
            "Disconnects": self.disconnects,
            "Reconnects": self.reconnects,
            "Failed reconnection attempts": self.reconnect_failures,
            "Commands refused (instrument limits)": self.refused_commands,
            "Replies later than the wait": self.late_replies,
            "Ticks without a new sample": self.ticks_without_sample,
            "Last reply": _short(self.last_reply),
            "Exchange p50 (us)": _percentile(self.exchange_us, 50),
            "Exchange p99 (us)": _percentile(self.exchange_us, 99),
        }

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0 + 3 * self.timeout_ms * 1e-3)
        self._close_resource()
        if self._rm is not None:
            try:
                self._rm.close()
            except Exception:  # noqa: BLE001 - closing: nothing left to do
                pass
            self._rm = None

    def write_now(self, command: float, timeout_s: float = 0.5) -> bool:
        """Hand ``command`` to the I/O thread and wait until it is written (shutdown's safe command)."""
        with self._cond:
            self._seq += 1
            seq = self._seq
            self._slot = (seq, command)
            self._cond.notify_all()
            deadline = time.monotonic() + timeout_s
            while self._done < seq and self._thread is not None and self._thread.is_alive():
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return False
                self._cond.wait(left)
            return self._done >= seq and self._last_written == command

    # ---------------------------------------------------------------- I/O side
    def _connect(self) -> None:
        kwargs = dict(read_termination=self.read_termination or None,
                      write_termination=self.write_termination,
                      timeout=self.timeout_ms, open_timeout=int(self.open_timeout_ms))
        if self.baud_rate and self.resource.upper().startswith("ASRL"):
            kwargs["baud_rate"] = self.baud_rate
        inst = self._rm.open_resource(self.resource, **kwargs)
        try:
            idn = ""
            if self.idn_query:
                inst.timeout = max(self.timeout_ms, self.open_timeout_ms)
                idn = inst.query(self.idn_query).strip()
                inst.timeout = self.timeout_ms
            for cmd in self.init_commands:
                inst.write(cmd)
            if not self.idn_query:
                # pyvisa-py reports a refused TCP connection only at the first I/O: check it
                self._peer_closed(inst, check_only=True)
        except Exception:
            try:
                inst.close()
            except Exception:  # noqa: BLE001
                pass
            raise
        sock = self._socket(inst)
        if sock is not None:  # pyvisa-py: no Nagle delay between the write and the query
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._inst = inst
        self.idn = idn
        self._connected = True
        self._conn_reason = ""
        self._consecutive_timeouts = 0
        self._failed_in_row = 0

    def _close_resource(self) -> None:
        inst, self._inst = self._inst, None
        if inst is not None:
            try:
                inst.close()
            except Exception:  # noqa: BLE001 - a dead connection may not close cleanly
                pass

    def _socket(self, inst):
        """The pyvisa-py session's socket, or None (other backends, serial)."""
        try:
            sess = inst.visalib.sessions[inst.session]
        except Exception:  # noqa: BLE001 - not pyvisa-py, or a closed session
            return None
        sock = getattr(sess, "interface", None)
        return sock if isinstance(sock, socket.socket) else None

    def _peer_closed(self, inst, check_only: bool = False) -> bool:
        """True when the peer closed the TCP connection (pyvisa-py reads that as a timeout)."""
        sock = self._socket(inst)
        if sock is None:
            return False
        try:
            data = sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            if check_only:
                raise
            return True
        if data == b"" and check_only:
            raise ConnectionError("the peer closed the connection")
        return data == b""

    def _lost(self, reason: str) -> None:
        self._close_resource()
        self._connected = False
        self._conn_reason = reason
        self._next_attempt = time.monotonic() + self.reconnect_s
        self.disconnects += 1
        self._last_failure = reason
        self.event(ERROR, "disconnected",
                   f"instrument {self.resource} connection lost: {reason}; reconnecting every "
                   f"{self.reconnect_s:g} s, safe command meanwhile")

    def _drain(self, inst) -> None:
        """Discard replies already on their way (after a timeout), for at most 5 ms."""
        try:
            inst.timeout = 1
            t_end = time.monotonic() + 0.005
            while time.monotonic() < t_end:
                inst.read_raw()
        except self._pyvisa.errors.VisaIOError:
            pass
        finally:
            try:
                inst.timeout = self.timeout_ms
            except Exception:  # noqa: BLE001
                pass

    def _failure(self, kind: str, counter: str, message: str) -> None:
        self._last_failure = message
        self._failure_counts[counter] += 1
        if not self._in_failure:
            self._in_failure = True
            self._failure_t0 = time.monotonic()
            self.event(WARN, kind, message)

    #: SCHED_FIFO priority of the I/O thread (0: normal scheduling); the actuator node sets
    #: its loop's rt_priority here before open(), so the exchange runs at the loop's priority
    io_rt_priority = 0

    def _schedule(self) -> None:
        prio = int(self.io_rt_priority)
        if prio <= 0:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))  # this thread
        except (AttributeError, OSError) as exc:
            self.event(WARN, "scheduling", f"I/O thread: SCHED_FIFO {prio} refused ({exc}); "
                                           "normal scheduling")

    def _run(self) -> None:
        self._schedule()
        cond = self._cond
        errors = self._pyvisa.errors.VisaIOError
        timeout_code = self._pyvisa.constants.StatusCode.error_timeout
        written = 0
        self._next_attempt = 0.0
        while True:
            with cond:
                while not self._stop and self._slot[0] == written and self._connected:
                    cond.wait(0.1)
                if self._stop:
                    return
                seq, u = self._slot
            if not self._connected:
                now = time.monotonic()
                if now < self._next_attempt:
                    time.sleep(min(self._next_attempt - now, 0.05))
                    continue
                try:
                    self._connect()
                except Exception as exc:  # noqa: BLE001 - any failure: try again later
                    self.reconnect_failures += 1
                    self._conn_reason = f"reconnection failed: {_short(str(exc), 120)}"
                    self._next_attempt = time.monotonic() + self.reconnect_s
                    continue
                self.reconnects += 1
                self._awaiting_reading = True
                self.event(INFO, "reconnected",
                           f"instrument {self.resource} reconnected ({_short(self.idn, 80)})")
                continue
            inst = self._inst
            written = seq
            t_start = time.perf_counter()
            try:
                if not self.write_template:
                    self._last_written = u
                    reply = inst.query(self.query_text)
                elif not self.single_write:
                    inst.write(self.write_template.format(value=self.cscale * u + self.coffset))
                    self._last_written = u
                    if self.write_reply:
                        inst.read()
                    reply = inst.query(self.query_text)
                else:
                    # the set command and the query in one write: one system call, and one
                    # wake-up of the instrument's reader instead of two
                    inst.write_raw((self.write_template.format(value=self.cscale * u
                                                               + self.coffset)
                                    + self.write_termination + self.query_text
                                    + self.write_termination).encode(inst.encoding))
                    self._last_written = u
                    reply = inst.read()
            except errors as exc:
                if exc.error_code == timeout_code:
                    self.reply_timeouts += 1
                    self._consecutive_timeouts += 1
                    if self._peer_closed(inst):
                        self._lost("the instrument closed the connection")
                    elif self._consecutive_timeouts >= self.timeouts_to_reconnect:
                        self._lost(f"{self._consecutive_timeouts} reply timeouts in a row "
                                   f"({self.timeout_ms:g} ms each)")
                    else:
                        self._failure("reply_timeout", "reply timeouts",
                                      f"no reply to {self.query_text!r} within "
                                      f"{self.timeout_ms:g} ms")
                        self._drain(inst)
                else:
                    self._lost(f"I/O error: {_short(str(exc), 120)}")
                self._finish(seq, None)
                continue
            except Exception as exc:  # noqa: BLE001 - socket errors, a closed serial port
                self._lost(f"{type(exc).__name__}: {_short(str(exc), 120)}")
                self._finish(seq, None)
                continue
            self._consecutive_timeouts = 0
            self.last_reply = reply
            m = self.regex.search(reply)
            y = math.nan
            if m is not None:
                try:
                    y = self.rscale * float(m.group(1) if m.groups() else m.group(0)) + self.roffset
                except (TypeError, ValueError):
                    y = math.nan
            if not math.isfinite(y):
                self.unparsable_replies += 1
                self._failure("unparsable_reply", "unparsable replies",
                              f"reply {_short(reply)} to {self.query_text!r} does not parse as a "
                              f"finite number with {self.regex.pattern!r}")
                self._finish(seq, None)
                continue
            self.exchanges += 1
            self.exchange_us.append((time.perf_counter() - t_start) * 1e6)
            self._last_ok = time.monotonic()
            self._pending_since = None
            self._awaiting_reading = False
            if self._in_failure:
                self._in_failure = False
                counts = ", ".join(f"{n} {k}" for k, n in self._failure_counts.items() if n)
                self.event(WARN, "readings_back",
                           f"valid readings back after {self._last_ok - self._failure_t0:.3f} s "
                           f"({counts})")
                self._failure_counts = dict.fromkeys(self._failure_counts, 0)
            self._last_failure = ""
            self._finish(seq, (seq, u, y))

    def _finish(self, seq: int, result) -> None:
        self._failed_in_row = 0 if result is not None else self._failed_in_row + 1
        with self._cond:
            self._done = seq
            if result is not None:
                self._result = result
            self._cond.notify_all()
