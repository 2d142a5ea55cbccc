"""The actuator node's side of the drivers: parameters, the instrument plant, its diagnostics.

The actuator node (:mod:`phaser_ros.nodes.actuator`) declares
:data:`DRIVER_PARAMETERS` (``driver`` and the built-in ``visa.*``; a plug-in
driver's parameters with :func:`plugin_parameters`) and makes its plant at
configure time with :func:`make_plant`:

* ``driver:=sim`` (the default): the transducer the
  :class:`~phaser_ros.drivers.sim.SimDriver` builds, stepped by the loop
  directly -- the node's behaviour before drivers existed, bit for bit;
* any other driver: an :class:`InstrumentPlant` around it, which the loop
  steps the same way (``step(u)`` per tick) and which adds the instrument's
  rules: while the driver reports a fault (no valid reading for
  ``<driver>.fault_timeout_s``, the connection down) the tick applies the
  node's safe command instead of the controller's, and a tick without a new
  sample publishes nothing (``step`` returns NaN). Its check
  ``actuator: instrument`` in ``/diagnostics`` is ERROR while a fault lasts
  and at the first report after one ended, saying what happened; the
  driver's events are logged from the executor at each report.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Callable

from phaser_ros.drivers import Driver, DriverError, load_driver
from phaser_ros.drivers.sim import SimDriver
from phaser_ros.drivers.visa import VisaDriver

from .diagnostics import ERROR, OK, WARN, FunctionCheck, Status
from .params import ParamSpec

__all__ = ["DRIVER_PARAMETERS", "plugin_parameters", "driver_specs", "driver_values",
           "open_driver", "make_plant", "InstrumentPlant"]


def _spec(prefix: str, p) -> ParamSpec:
    return ParamSpec(f"{prefix}.{p.name}", p.default, p.description, units=p.units,
                     range=p.range, choices=p.choices, read_only=True)


#: ``driver`` and the built-in drivers' parameters (the sim driver has none)
DRIVER_PARAMETERS = (
    ParamSpec("driver", "sim",
              "what the loop drives: 'sim' (the simulated transducer), 'visa' (an instrument "
              "through PyVISA, the visa.* parameters) or a plug-in of the entry-point group "
              "phaser_ros.drivers (its parameters <driver>.*)", read_only=True),
    *(_spec("visa", p) for p in VisaDriver.PARAMETERS),
)


def plugin_parameters(node_or_name) -> tuple[ParamSpec, ...]:
    """The ParamSpecs of a plug-in driver (``<driver>.<name>``); () for the built-ins.

    ``node_or_name``: the driver's name, or a node whose ``driver`` parameter
    override (``-p driver:=NAME``, a parameter file) names it -- read before
    the parameters are declared, since a plug-in's parameters depend on it.
    An unknown driver gives () here; configure then fails naming it.
    """
    name = node_or_name
    if not isinstance(name, str):
        override = getattr(node_or_name, "_parameter_overrides", {}).get("driver")
        name = override.value if override is not None else "sim"
    if not isinstance(name, str) or name in ("sim", "visa"):
        return ()  # visa.*: in DRIVER_PARAMETERS
    return driver_specs(name)


def driver_specs(name: str, prefix: str = "") -> tuple[ParamSpec, ...]:
    """The read-only ParamSpecs of driver ``name``, named ``<prefix><name>.<param>``.

    () for ``sim`` (no parameters) and for a driver that does not load (an
    unknown name: :func:`open_driver` then refuses it, naming it). The
    multi-channel actuator declares a channel's as ``<channel>.<driver>.<param>``
    (``prefix`` ``'x.'``).
    """
    if name == "sim":
        return ()
    try:
        cls = VisaDriver if name == "visa" else load_driver(name)
    except ValueError:
        return ()
    return tuple(_spec(prefix + name, p) for p in cls.PARAMETERS)


def open_driver(name: str, params: dict[str, Any], *, preset: str, rate_hz: float,
                noise_std: float = 0.0, seed: int | None = None, rt_priority: int = 0) -> Driver:
    """Load driver ``name``, make it with ``params`` (short names) and open it.

    Parameters
    ----------
    name : str
        A built-in driver or a plug-in of the entry-point group.
    params : dict
        The driver's parameters by short name (``resource``, ``timeout_ms``).
    preset, rate_hz, noise_std, seed
        As :class:`phaser_ros.drivers.Driver` takes them (``rate_hz`` in Hz,
        ``noise_std`` in output units).
    rt_priority : int
        The loop thread's SCHED_FIFO priority: a driver with an I/O thread
        (``io_rt_priority``) runs it at the same one.

    Raises
    ------
    ValueError
        Unknown driver, a bad parameter, or an instrument that cannot be
        opened (``driver 'visa': cannot open '...': ...``).
    """
    driver = load_driver(name)(params, preset=preset, rate_hz=rate_hz, noise_std=noise_std,
                               seed=seed)
    if hasattr(driver, "io_rt_priority"):  # its I/O thread at the loop thread's priority
        driver.io_rt_priority = int(rt_priority)
    try:
        driver.open()
    except DriverError as exc:  # a configure failure (the node stays unconfigured), with why
        raise ValueError(f"driver {name!r}: {exc}") from None
    return driver


def driver_values(driver: str, values: dict[str, Any]) -> dict[str, Any]:
    """The ``<driver>.*`` entries of the node's parameter values, by short name."""
    head = driver + "."
    return {k[len(head):]: v for k, v in values.items() if k.startswith(head)}


def make_plant(node, values: dict[str, Any], rate_hz: float):
    """The plant of the actuator node's loop for ``values['driver']`` (configure time).

    Returns a :class:`phaser_ros.core.transducer.Transducer` for ``sim``, an
    :class:`InstrumentPlant` (opened, its check added to ``node.updater``)
    otherwise. Raises ``ValueError``/:class:`DriverError` naming what is
    wrong (unknown driver, bad parameter, instrument unreachable).
    """
    name = values.get("driver", "sim")
    seed = None if values["seed"] < 0 else values["seed"]
    common = dict(preset=values["preset"], rate_hz=rate_hz, noise_std=values["noise_std"],
                  seed=seed)
    if name == "sim":
        return SimDriver({}, **common).plant
    driver = open_driver(name, driver_values(name, values), **common,
                         rt_priority=int(values.get("rt_priority", 0)))
    plant = InstrumentPlant(driver, safe=lambda: node._safe, logger=node.get_logger())
    node.updater.add(FunctionCheck("instrument", plant.check))
    return plant


class InstrumentPlant:
    """A driver stepped like the simulated plant, with the instrument's fault rule.

    Parameters
    ----------
    driver : Driver
        Opened driver.
    safe : callable() -> float
        The node's current safe command (input units).
    logger : rclpy logger or None
        Where :meth:`check` logs the driver's events.
    label : str
        What the log lines begin with (``'instrument'``; the multi-channel
        actuator: ``'channel x instrument'``).
    """

    def __init__(self, driver: Driver, safe: Callable[[], float], logger=None,
                 label: str = "instrument") -> None:
        self.driver = driver
        self.safe = safe
        self.logger = logger
        self.label = label
        self.command = math.nan  # the command of the sample step() returned last
        self.applied = math.nan  # the command this tick handed to the driver
        self.faults = 0  # fault episodes begun
        self.fault_cycles = 0  # ticks at the safe command because of a fault
        self.ticks_without_sample = 0
        self.resets_refused = 0
        self._fault = ""
        self._fault_first = ""
        self._fault_t0 = 0.0
        self._fault_c0 = 0
        self._ticks = 0
        #: ended fault episodes (ticks, cycles at the safe command, what), loop -> executor
        self._ended: deque[tuple[int, int, str]] = deque(maxlen=256)
        self._report_error = ""
        self._closed = False
        self._seen = (0, 0)  # (ticks, ticks without a sample) at the last report

    # ------------------------------------------------------------- loop side
    def step(self, u: float) -> float:
        """Apply ``u`` (the safe command during a fault); the new sample's displacement or NaN."""
        self._ticks += 1
        fault = self.driver.fault
        if fault:
            if not self._fault:
                self.faults += 1
                self._fault_t0 = self._ticks
                self._fault_c0 = self.fault_cycles
                self._fault_first = fault
            self._fault = fault
            self.fault_cycles += 1
            u = self.safe()
        elif self._fault:
            what = self._fault_first
            if self._fault.split(" for ")[0] != what.split(" for ")[0]:
                what += f"; then {self._fault}"
            self._ended.append((self._ticks - self._fault_t0, self.fault_cycles - self._fault_c0,
                                what))
            self._fault = ""
        self.applied = u
        sample = self.driver.exchange(u)
        if sample is None:
            self.ticks_without_sample += 1
            return math.nan
        self.command = sample.command
        return sample.displacement

    def reset(self, u: float) -> None:
        if not self.driver.reset(u):
            self.resets_refused += 1

    # --------------------------------------------------------- executor side
    def log_events(self) -> None:
        for ev in self.driver.take_events():
            if self.logger is None:
                continue
            # one call site per severity: rclpy refuses a call site whose severity changes
            text = f"{self.label}: {ev.message}"
            if ev.level == "error":
                self.logger.error(text)
            elif ev.level == "warn":
                self.logger.warning(text)
            else:
                self.logger.info(text)

    def check(self, stat: Status, now_s: float) -> None:
        """``actuator: instrument``: ERROR during a fault and at the report after one."""
        self.log_events()
        for key, value in self.driver.status().items():
            stat.add(key, value)
        stat.add("Fault episodes", self.faults)
        stat.add("Ticks at the safe command (fault)", self.fault_cycles)
        stat.add("Ticks without a new sample", self.ticks_without_sample)
        if self.resets_refused:
            stat.add("Resets the instrument cannot do", self.resets_refused)
        while self._ended:
            ticks, cycles, what = self._ended.popleft()
            self._report_error = (f"{self.label} fault for {ticks} ticks ({cycles} at the safe "
                                  f"command {self.safe():g}): {what}; readings back")
            if self.logger is not None:
                self.logger.warning(self._report_error)
        fault = self._fault
        ended, self._report_error = self._report_error, ""
        ticks, without = self._ticks - self._seen[0], self.ticks_without_sample - self._seen[1]
        self._seen = (self._ticks, self.ticks_without_sample)
        if fault:
            stat.summary(ERROR, f"{fault}: applying the safe command {self.safe():g}")
        elif ended:
            stat.summary(ERROR, ended)
        elif without > 0.01 * ticks:
            stat.summary(WARN, f"{without} of {ticks} ticks since the last report without a "
                               "new sample (replies later than the wait, lost ones)")
        else:
            stat.summary(OK, "instrument answering")

    def close(self) -> None:
        """Write the safe command and wait for it (bounded), then disconnect."""
        if self._closed:
            return
        self._closed = True
        write_now = getattr(self.driver, "write_now", None)
        try:
            if write_now is not None and not self.driver.fault:
                write_now(self.safe())
        finally:
            self.driver.close()
            self.log_events()

