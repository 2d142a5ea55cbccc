"""Diagnostics checks as small classes, testable without a node.

Modelled on ros/diagnostics ``diagnostic_updater`` (which is not a wheel):
a check has a ``name`` and ``run(status, now_s)`` that fills a
:class:`Status` (level, message, key/values). An :class:`Updater` runs its
checks and names each status ``"<node>: <check>"``; :func:`to_diagnostic_array`
turns the statuses into a ``diagnostic_msgs/DiagnosticArray`` for
``/diagnostics``. Levels: OK, WARN, ERROR, STALE (0..3, as in
``diagnostic_msgs/DiagnosticStatus``).

Nothing here imports rclpy; the message types are imported only by
:func:`to_diagnostic_array`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

__all__ = [
    "OK",
    "WARN",
    "ERROR",
    "STALE",
    "LEVEL_NAMES",
    "Status",
    "Check",
    "FunctionCheck",
    "FrequencyCheck",
    "StalenessCheck",
    "ThresholdCheck",
    "CounterCheck",
    "LoopTimingCheck",
    "Updater",
    "to_diagnostic_array",
]

OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}


@dataclass
class Status:
    """Result of one check: level, message and key/value pairs."""

    name: str = ""
    level: int = OK
    message: str = ""
    hardware_id: str = ""
    values: list[tuple[str, str]] = field(default_factory=list)

    def summary(self, level: int, message: str) -> None:
        """Set level and message."""
        self.level = level
        self.message = message

    def merge(self, level: int, message: str) -> None:
        """Raise the level to ``level`` if higher; join messages of the worst level."""
        if level > self.level or not self.message:
            self.level, self.message = level, message
        elif level == self.level and message:
            self.message = f"{self.message}; {message}"

    def add(self, key: str, value: object) -> None:
        """Add a key/value pair (floats formatted with 6 significant digits)."""
        if isinstance(value, float):
            text = f"{value:.6g}"
        elif isinstance(value, bool):
            text = "true" if value else "false"
        else:
            text = str(value)
        self.values.append((key, text))

    def value(self, key: str) -> str | None:
        """The value of ``key`` (first match), or None."""
        for k, v in self.values:
            if k == key:
                return v
        return None


class Check:
    """Base class: subclasses set :attr:`name` and implement :meth:`run`."""

    name = "check"

    def run(self, stat: Status, now_s: float) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


class FunctionCheck(Check):
    """Wrap ``fn(stat, now_s)`` as a check named ``name``."""

    def __init__(self, name: str, fn: Callable[[Status, float], None]) -> None:
        self.name = name
        self._fn = fn

    def run(self, stat: Status, now_s: float) -> None:
        self._fn(stat, now_s)


class FrequencyCheck(Check):
    """Rate of an event counter against an expected rate.

    Feed it ``update(count, t_s)`` (a monotonically increasing counter and its
    time, e.g. the controller's ``cycle`` field and message stamp, which makes
    the rate immune to dropped messages). Each :meth:`run` reports the rate
    over the interval since the previous run as "Actual frequency (Hz)".

    Parameters
    ----------
    name : str
        Check name.
    expected_hz : float
        Expected rate (Hz), > 0.
    warn_fraction, error_fraction : float
        WARN / ERROR when the rate is off by more than this fraction of
        ``expected_hz`` (0 < warn <= error).
    """

    def __init__(self, name: str, expected_hz: float, warn_fraction: float = 0.05,
                 error_fraction: float = 0.5) -> None:
        if not (math.isfinite(expected_hz) and expected_hz > 0):
            raise ValueError(f"expected_hz must be > 0, got {expected_hz!r}")
        if not (0 < warn_fraction <= error_fraction):
            raise ValueError(
                f"need 0 < warn_fraction <= error_fraction, got {warn_fraction!r}, "
                f"{error_fraction!r}")
        self.name = name
        self.expected_hz = float(expected_hz)
        self.warn_fraction = float(warn_fraction)
        self.error_fraction = float(error_fraction)
        self._latest: tuple[int, float] | None = None
        self._previous: tuple[int, float] | None = None
        self.rate_hz = math.nan

    def update(self, count: int, t_s: float) -> None:
        """Record the counter value ``count`` at time ``t_s`` (s)."""
        self._latest = (count, t_s)

    def reset(self) -> None:
        self._latest = self._previous = None
        self.rate_hz = math.nan

    def run(self, stat: Status, now_s: float) -> None:
        latest, previous = self._latest, self._previous
        stat.add("Expected frequency (Hz)", self.expected_hz)
        if latest is None:
            stat.summary(STALE, "no data")
            return
        self._previous = latest
        if previous is None:
            stat.summary(OK, "first data, rate pending")
            return
        dn = latest[0] - previous[0]
        dt = latest[1] - previous[1]
        if dn <= 0 or dt <= 0:
            stat.summary(STALE, "no new data since the last report")
            self.rate_hz = math.nan
            stat.add("Actual frequency (Hz)", math.nan)
            return
        self.rate_hz = dn / dt
        stat.add("Actual frequency (Hz)", self.rate_hz)
        off = abs(self.rate_hz - self.expected_hz) / self.expected_hz
        if off > self.error_fraction:
            stat.summary(ERROR, f"rate {self.rate_hz:.1f} Hz, expected {self.expected_hz:g} Hz")
        elif off > self.warn_fraction:
            stat.summary(WARN, f"rate {self.rate_hz:.1f} Hz, expected {self.expected_hz:g} Hz")
        else:
            stat.summary(OK, f"rate {self.rate_hz:.1f} Hz")


class StalenessCheck(Check):
    """Time since the last input against a timeout.

    Parameters
    ----------
    name : str
        Check name.
    timeout_s : float
        Input older than this (s) is stale.
    stale_level : int
        Level reported when stale: STALE for a monitored signal, ERROR where
        staleness is a fault (the controller's displacement feedback).
    what : str
        What the input is, for the message.
    """

    def __init__(self, name: str, timeout_s: float, stale_level: int = STALE,
                 what: str = "input") -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        self.name = name
        self.timeout_s = float(timeout_s)
        self.stale_level = stale_level
        self.what = what
        self.last_s: float | None = None
        self.stale_events = 0

    def touch(self, t_s: float) -> None:
        """Record an input arrival at ``t_s`` (s, same clock as ``now_s``)."""
        self.last_s = t_s

    def age_s(self, now_s: float) -> float:
        return math.inf if self.last_s is None else now_s - self.last_s

    def run(self, stat: Status, now_s: float) -> None:
        age = self.age_s(now_s)
        stat.add("Timeout (s)", self.timeout_s)
        stat.add("Age (s)", age)
        if self.stale_events:
            stat.add("Stale events", self.stale_events)
        if self.last_s is None:
            stat.summary(self.stale_level, f"no {self.what} received")
        elif age > self.timeout_s:
            stat.summary(self.stale_level,
                         f"{self.what} stale for {age:.3f} s (timeout {self.timeout_s:g} s)")
        else:
            stat.summary(OK, f"{self.what} fresh")


class ThresholdCheck(Check):
    """A scalar against WARN and ERROR thresholds (higher is worse).

    Parameters
    ----------
    name : str
        Check name.
    warn, error : float
        Thresholds, ``warn <= error``; values above them give WARN / ERROR.
    label : str
        Name of the value in the key/values and the message.
    """

    def __init__(self, name: str, warn: float, error: float, label: str = "value") -> None:
        self.name = name
        self.label = label
        self.set_thresholds(warn, error)
        self.latest: float | None = None
        self.extra: list[tuple[str, object]] = []

    def set_thresholds(self, warn: float, error: float) -> None:
        if not (math.isfinite(warn) and math.isfinite(error) and warn <= error):
            raise ValueError(f"need finite warn <= error, got warn={warn!r}, error={error!r}")
        self.warn = float(warn)
        self.error = float(error)

    def update(self, value: float, *extra: tuple[str, object]) -> None:
        """Record the latest value (and optional extra key/values to report)."""
        self.latest = value
        self.extra = list(extra)

    def reset(self) -> None:
        self.latest = None
        self.extra = []

    def run(self, stat: Status, now_s: float) -> None:
        stat.add(f"{self.label} warn threshold", self.warn)
        stat.add(f"{self.label} error threshold", self.error)
        for k, v in self.extra:
            stat.add(k, v)
        v = self.latest
        if v is None:
            stat.summary(OK, f"no {self.label} yet")
            return
        stat.add(self.label, v)
        if not math.isfinite(v) or v > self.error:
            stat.summary(ERROR, f"{self.label} {v:.4g} above {self.error:g}")
        elif v > self.warn:
            stat.summary(WARN, f"{self.label} {v:.4g} above {self.warn:g}")
        else:
            stat.summary(OK, f"{self.label} {v:.4g}")


class CounterCheck(Check):
    """Named event counters; WARN while any increased since the last report.

    The counters are cumulative (reported as they are); the level says
    whether there were *new* events in the last reporting interval, so a
    burst of bad input shows as WARN and clears once it stops.

    Parameters
    ----------
    name : str
        Check name.
    what : str
        What is counted (for the message), e.g. ``"rejected setpoints"``.
    level : int
        Level reported while counts increase (WARN by default).
    """

    def __init__(self, name: str, what: str, level: int = WARN) -> None:
        self.name = name
        self.what = what
        self.level = level
        self.counts: dict[str, int] = {}
        self._reported: dict[str, int] = {}

    def update(self, **counts: int) -> None:
        """Set the current cumulative counts (keyword = counter name)."""
        self.counts.update(counts)

    def reset(self) -> None:
        self.counts = {k: 0 for k in self.counts}
        self._reported = {}

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def run(self, stat: Status, now_s: float) -> None:
        for k, v in self.counts.items():
            stat.add(k, v)
        new = {k: v - self._reported.get(k, 0) for k, v in self.counts.items()}
        self._reported = dict(self.counts)
        new_total = sum(n for n in new.values() if n > 0)
        stat.add(f"Total {self.what}", self.total)
        if new_total > 0:
            detail = ", ".join(f"{k} {n}" for k, n in new.items() if n > 0)
            stat.summary(self.level, f"{new_total} new {self.what} ({detail})")
        else:
            stat.summary(OK, f"no new {self.what} (total {self.total})")


class LoopTimingCheck(FrequencyCheck):
    """Fixed-rate loop health: achieved rate, skipped cycles and stalls in the window.

    ``update(cycles, t_s, overruns, stalls=(), **extra)``: the loop's cycle
    counter and its time (s), its cumulative overrun (skipped-cycle) count,
    the lengths (s) of the stalls -- periods longer than
    :attr:`stall_threshold_s` -- that ended since the last update, and extra
    key/values to report (period p99, compute time, latency ...).

    The level is the worst of: the rate check (:class:`FrequencyCheck`);
    the fraction of skipped cycles in the window since the last report,
    ``skipped / (run + skipped)``, against tolerance bands as
    diagnostic_updater's frequency status does (WARN above
    ``skip_warn_fraction``, ERROR above ``skip_error_fraction``) -- a single
    skipped cycle on a normal machine is not a warning; ERROR if a stall
    ended in the window (the node logs each at WARN with its length).

    Parameters
    ----------
    name : str
        Check name.
    expected_hz : float
        Nominal loop rate (Hz).
    warn_fraction, error_fraction : float
        Rate tolerance bands (fractions of ``expected_hz``).
    skip_warn_fraction, skip_error_fraction : float
        Skipped-cycle fraction bands (0 <= warn <= error < 1); default 1 % and 10 %.
    stall_threshold_s : float
        A period longer than this (s) is a stall (reported only; the loop
        detects them); ``inf`` = none.
    """

    def __init__(self, name: str, expected_hz: float, warn_fraction: float = 0.05,
                 error_fraction: float = 0.5, skip_warn_fraction: float = 0.01,
                 skip_error_fraction: float = 0.1, stall_threshold_s: float = math.inf) -> None:
        super().__init__(name, expected_hz, warn_fraction, error_fraction)
        if not (0.0 <= skip_warn_fraction <= skip_error_fraction < 1.0):
            raise ValueError(f"need 0 <= skip_warn_fraction <= skip_error_fraction < 1, got "
                             f"{skip_warn_fraction!r}, {skip_error_fraction!r}")
        if not stall_threshold_s > 0:
            raise ValueError(f"stall_threshold_s must be > 0, got {stall_threshold_s!r}")
        self.skip_warn_fraction = float(skip_warn_fraction)
        self.skip_error_fraction = float(skip_error_fraction)
        self.stall_threshold_s = float(stall_threshold_s)
        self.overruns = 0
        self._reported_overruns = 0
        self._stalls: list[float] = []
        self.stalls_total = 0
        self.extra: dict[str, object] = {}

    def update(self, count: int, t_s: float, overruns: int = 0, stalls=(),
               **extra: object) -> None:
        super().update(count, t_s)
        self.overruns = int(overruns)
        self._stalls.extend(float(d) for d in stalls)
        self.extra = extra

    def reset(self) -> None:
        super().reset()
        self.overruns = self._reported_overruns = 0
        self._stalls = []
        self.stalls_total = 0
        self.extra = {}

    def run(self, stat: Status, now_s: float) -> None:
        previous, latest = self._previous, self._latest
        super().run(stat, now_s)
        skipped = self.overruns - self._reported_overruns
        self._reported_overruns = self.overruns
        ran = latest[0] - previous[0] if previous is not None and latest is not None else 0
        total = max(ran, 0) + skipped
        fraction = skipped / total if total > 0 else 0.0
        stalls, self._stalls = self._stalls, []
        self.stalls_total += len(stalls)
        stat.add("Overruns (skipped cycles)", self.overruns)
        stat.add("Skipped cycles in window", skipped)
        stat.add("Skipped fraction in window (%)", 100.0 * fraction)
        stat.add("Skipped fraction WARN / ERROR above (%)",
                 f"{100 * self.skip_warn_fraction:g} / {100 * self.skip_error_fraction:g}")
        stat.add("Stall threshold (ms)", 1e3 * self.stall_threshold_s)
        stat.add("Stalls in window", len(stalls))
        stat.add("Longest stall in window (ms)", 1e3 * max(stalls) if stalls else 0.0)
        stat.add("Stalls total", self.stalls_total)
        for k, v in self.extra.items():
            stat.add(k, v)
        if stalls:
            stat.merge(ERROR, f"loop stalled {len(stalls)} time(s) since the last report, "
                              f"longest {1e3 * max(stalls):.1f} ms (> "
                              f"{1e3 * self.stall_threshold_s:g} ms)")
        if fraction > self.skip_error_fraction:
            stat.merge(ERROR, f"{skipped} cycles skipped ({100 * fraction:.1f} % of the window)")
        elif fraction > self.skip_warn_fraction:
            stat.merge(WARN, f"{skipped} cycles skipped ({100 * fraction:.1f} % of the window)")


class Updater:
    """Runs checks and names each status ``"<node>: <check>"``.

    Parameters
    ----------
    node_name : str
        Prefix of the status names.
    hardware_id : str
        ``hardware_id`` of every status.
    checks : iterable of Check
        Initial checks (more with :meth:`add`).
    """

    def __init__(self, node_name: str, hardware_id: str = "",
                 checks: Iterable[Check] = ()) -> None:
        self.node_name = node_name
        self.hardware_id = hardware_id
        self.checks: list[Check] = list(checks)

    def add(self, check: Check) -> Check:
        self.checks.append(check)
        return check

    def run(self, now_s: float) -> list[Status]:
        """Run every check; a check that raises reports ERROR with the exception."""
        out = []
        for check in self.checks:
            stat = Status(name=f"{self.node_name}: {check.name}", hardware_id=self.hardware_id)
            try:
                check.run(stat, now_s)
            except Exception as exc:  # noqa: BLE001 - a broken check must not kill the node
                stat.summary(ERROR, f"check failed: {exc!r}")
            out.append(stat)
        return out


def to_diagnostic_array(statuses: Sequence[Status], stamp=None):
    """Build a ``diagnostic_msgs/msg/DiagnosticArray`` from ``statuses``.

    Parameters
    ----------
    statuses : sequence of Status
    stamp : builtin_interfaces/msg/Time, optional
        Header stamp.
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    arr = DiagnosticArray()
    if stamp is not None:
        arr.header.stamp = stamp
    for s in statuses:
        arr.status.append(DiagnosticStatus(
            level=bytes([s.level]),
            name=s.name,
            message=s.message,
            hardware_id=s.hardware_id,
            values=[KeyValue(key=k, value=v) for k, v in s.values],
        ))
    return arr
