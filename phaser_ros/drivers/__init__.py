"""Actuator drivers: the hardware behind the actuator node, chosen by name.

Built in: ``sim`` (:class:`~phaser_ros.drivers.sim.SimDriver`, the simulated
transducer, the default) and ``visa``
(:class:`~phaser_ros.drivers.visa.VisaDriver`, an instrument through
PyVISA). A lab adds its own without forking: a :class:`Driver` subclass
registered in its package's entry-point group ``phaser_ros.drivers``::

    # pyproject.toml of the lab's package
    [project.entry-points."phaser_ros.drivers"]
    mystage = "mylab.stage:StageDriver"

and ``--ros-args -p driver:=mystage -p mystage.port:=...``
(docs/instruments.md).
"""

from __future__ import annotations

import importlib
from importlib import metadata

from .base import Driver, DriverError, DriverEvent, DriverParam, Sample

__all__ = ["Driver", "DriverError", "DriverEvent", "DriverParam", "Sample",
           "ENTRY_POINT_GROUP", "BUILTIN", "available_drivers", "load_driver"]

#: the entry-point group plug-in drivers register in
ENTRY_POINT_GROUP = "phaser_ros.drivers"

#: built-in driver name -> "module:Class" (imported only when chosen)
BUILTIN = {
    "sim": "phaser_ros.drivers.sim:SimDriver",
    "visa": "phaser_ros.drivers.visa:VisaDriver",
}


def _plugins() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def available_drivers() -> list[str]:
    """Names of the built-in and installed plug-in drivers, sorted."""
    return sorted(set(BUILTIN) | set(_plugins()))


def load_driver(name: str) -> type[Driver]:
    """The driver class called ``name`` (built-in first, then the entry points).

    Raises
    ------
    ValueError
        No such driver (the message lists the available ones), or the entry
        point does not name a :class:`Driver` subclass, or it fails to import.
    """
    if name in BUILTIN:
        module, _, attr = BUILTIN[name].partition(":")
        cls = getattr(importlib.import_module(module), attr)
    else:
        eps = _plugins()
        if name not in eps:
            raise ValueError(f"unknown driver {name!r}; available: {', '.join(available_drivers())}"
                             f" (plug-ins register in the entry-point group {ENTRY_POINT_GROUP!r})")
        try:
            cls = eps[name].load()
        except Exception as exc:  # noqa: BLE001 - a broken plug-in is reported, not raised through
            raise ValueError(f"driver {name!r} ({eps[name].value}) failed to load: "
                             f"{type(exc).__name__}: {exc}") from None
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise ValueError(f"driver {name!r} is {cls!r}, not a subclass of "
                         "phaser_ros.drivers.Driver")
    return cls
