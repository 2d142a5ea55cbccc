"""The actuator driver interface: what the actuator node asks of the hardware.

The actuator node (:mod:`phaser_ros.nodes.actuator`) owns the fixed-rate
loop and every safety rule (command limits, the missing-command rule, the
command timeout and the safe command, diagnostics, the ``command_applied``
echo). A driver only writes the command and reads the displacement, once
per loop tick, through :meth:`Driver.exchange`.

A driver is a subclass of :class:`Driver` found by name: the built-ins
(``sim``, ``visa``) or a class a lab registers in the entry-point group
``phaser_ros.drivers`` (:func:`phaser_ros.drivers.load_driver`). Its
parameters (:attr:`Driver.PARAMETERS`) become read-only ROS parameters of
the actuator node named ``<driver name>.<parameter>``.

This module imports the standard library only (no rclpy, no numpy).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple

__all__ = [
    "DriverParam",
    "DriverEvent",
    "Sample",
    "Driver",
    "DriverError",
    "ERROR",
    "WARN",
    "INFO",
]

#: event levels (the node logs them at that level; ERROR also makes the
#: ``actuator: instrument`` diagnostic ERROR until its next report)
INFO, WARN, ERROR = "info", "warn", "error"


class DriverError(RuntimeError):
    """A driver that cannot be configured or opened (the message says why)."""


@dataclass(frozen=True)
class DriverParam:
    """One parameter of a driver (declared by the node as ``<driver>.<name>``).

    Parameters
    ----------
    name : str
        Name inside the driver's namespace (``resource``, ``timeout_ms``).
    default : bool | int | float | str
        Default value; its Python type is the parameter's type.
    description : str
        One sentence.
    units : str
        Units of the value, empty if none.
    range : (float, float) or None
        Inclusive range of a numeric parameter.
    choices : tuple of str
        Allowed values of a string parameter.
    """

    name: str
    default: Any
    description: str
    units: str = ""
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] = ()


class DriverEvent(NamedTuple):
    """Something the node should log and count (from :meth:`Driver.take_events`)."""

    #: monotonic time of the event (s)
    t: float
    #: ``"info"``, ``"warn"`` or ``"error"``
    level: str
    #: short machine-readable kind: ``reply_timeout``, ``unparsable_reply``,
    #: ``disconnected``, ``reconnected``, ``refused_command``, ...
    kind: str
    #: one human-readable line
    message: str


class Sample(NamedTuple):
    """One completed exchange: the command the instrument was given and what it read."""

    #: the command written (input units), exactly as the node passed it
    command: float
    #: the displacement read after it (output units)
    displacement: float


class Driver:
    """Base class of actuator drivers.

    Parameters
    ----------
    params : mapping
        The driver's own parameters by short name (:attr:`PARAMETERS`, defaults
        filled in).
    preset : str
        The actuator node's ``preset`` (a driver may use it or ignore it).
    rate_hz : float
        The node's loop rate (Hz): :meth:`exchange` is called at this rate.
    noise_std : float
        The node's ``noise_std`` (output units; the simulated driver's sensor noise).
    seed : int or None
        The node's noise seed (None: fresh).

    Notes
    -----
    Life cycle, all called from the node: ``__init__`` (check parameters,
    raise :class:`DriverError` or ``ValueError`` naming the value), then
    :meth:`open` once (configure time), then :meth:`exchange` once per tick
    from the loop thread, :meth:`status` and :meth:`take_events` from the
    executor (diagnostics), and :meth:`close` once at shutdown.
    :meth:`exchange` must return within a bounded time, much less than the
    loop period: a driver whose I/O can be slow does it on its own thread
    (as :class:`phaser_ros.drivers.visa.VisaDriver` does).
    """

    #: the name the node's ``driver`` parameter selects
    name = "base"
    #: the driver's parameters (declared by the node as ``<name>.<param>``)
    PARAMETERS: tuple[DriverParam, ...] = ()

    def __init__(self, params: Mapping[str, Any], *, preset: str = "piezo",
                 rate_hz: float = 1000.0, noise_std: float = 0.0,
                 seed: int | None = None) -> None:
        known = {p.name for p in self.PARAMETERS}
        unknown = set(params) - known
        if unknown:
            raise ValueError(f"driver {self.name!r}: unknown parameter(s) {sorted(unknown)}; "
                             f"known: {sorted(known)}")
        self.params = {p.name: p.default for p in self.PARAMETERS}
        self.params.update(params)
        rate = float(rate_hz)
        if not (math.isfinite(rate) and rate > 0.0):
            raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
        self.rate_hz = rate
        self.preset = preset
        self.noise_std = noise_std
        self.seed = seed
        self._events: deque[DriverEvent] = deque(maxlen=1000)
        self.events_dropped = 0

    # ---------------------------------------------------------------- interface
    @property
    def command_limits(self) -> tuple[float, float]:
        """The instrument's command range ``(lo, hi)`` (input units).

        The node counts commands beyond it (``commands beyond driver limit``).
        """
        return (-math.inf, math.inf)

    def open(self) -> None:
        """Connect to the instrument (configure time); raise :class:`DriverError` if it cannot."""

    def exchange(self, command: float) -> Sample | None:
        """Apply ``command`` for this tick; return the newest completed sample or None.

        Parameters
        ----------
        command : float
            The command the node applies this tick (finite, input units).

        Returns
        -------
        Sample or None
            The newest exchange completed since the previous call (the node
            publishes its displacement and, as ``command_applied``, its
            command), or None when none completed (nothing is published).
        """
        raise NotImplementedError

    def reset(self, command: float) -> bool:
        """Put the hysteresis back to its initial state at rest under ``command``.

        Returns False when the driver cannot (a real instrument): the node
        then reports the reset as not done.
        """
        return False

    @property
    def fault(self) -> str:
        """Empty while the instrument answers; else what is wrong (the node applies the safe command)."""
        return ""

    def status(self) -> dict[str, Any]:
        """Key-value figures for ``/diagnostics`` (counters, state, resource)."""
        return {}

    def close(self) -> None:
        """Disconnect (shutdown); called once, after the last :meth:`exchange`."""

    # ------------------------------------------------------------------ helpers
    def event(self, level: str, kind: str, message: str) -> None:
        """Queue an event for the node to log (any thread)."""
        if len(self._events) == self._events.maxlen:
            self.events_dropped += 1
        self._events.append(DriverEvent(time.monotonic(), level, kind, message))

    def take_events(self) -> list[DriverEvent]:
        """The events queued since the last call (oldest first)."""
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out
