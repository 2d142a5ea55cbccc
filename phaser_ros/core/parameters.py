"""The controller's parameter contract, written once.

Each :class:`Parameter` states a name, its type, units, default, hard range
or choices, list lengths, cross-parameter rules in words, and one line of
documentation.  Everything else comes from :data:`CONTROLLER_PARAMETERS`:

* :class:`~phaser_ros.core.design.ControllerConfig` -- its fields, defaults
  and per-value checks (:func:`check_value`; the cross-parameter rules are
  checked in ``ControllerConfig.validate``);
* the controller node's parameter descriptors (range, choices, read-only,
  description), :mod:`phaser_ros.nodes.controller`;
* the parameter table of docs/parameters.md (``tools/param_table.py`` prints it from the
  node's descriptors; a test checks the file holds it);
* the YAML written by ``identify`` / ``tools/make_configs.py`` (units as
  comments) and ``ros/defaults.py`` (the keys, in this order).

>>> SPEC["integral_hz"].units, SPEC["integral_hz"].range
('Hz', (0.0, 10000.0))
>>> check_value(SPEC["order"], 20)
Traceback (most recent call last):
...
ValueError: order must lie in [1, 16], got 20
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from .control import MAGNITUDE_SOURCES, MODES

__all__ = [
    "Parameter",
    "CONTROLLER_PARAMETERS",
    "SPEC",
    "INVERSE_MODES",
    "CONFIG_MODES",
    "ESTIMATORS",
    "INTERPOLATIONS",
    "check_value",
    "ros_value",
    "constraint_text",
    "format_bound",
]

#: modes whose feed-forward is the online inverse of a Preisach model
#: (:class:`~phaser_ros.core.inverse.InverseFeedforwardController`); the
#: suffix names the phaser on the feedback path
INVERSE_MODES = ("inverse_preisach", "inverse_preisach_fixed", "inverse_preisach_variable")

#: every mode a configuration (and the controller node) accepts
CONFIG_MODES = MODES + INVERSE_MODES

ESTIMATORS = ("loop", "instantaneous")
INTERPOLATIONS = ("pchip", "linear")

_ANGLE = (-89.9, 89.9)


@dataclass(frozen=True)
class Parameter:
    """One controller parameter.

    Attributes
    ----------
    name : str
        ROS parameter and ``ControllerConfig`` field name.
    type : type
        ``float``, ``int``, ``bool``, ``str`` or ``list`` (a list of floats).
    default : Any
        ``ControllerConfig``'s default (None: required).  The node's defaults
        are the shipped design (:mod:`phaser_ros.ros.defaults`) where it has one.
    doc : str
        One line: what it is.
    units : str
        Units of the value (of each element of a list); empty if none.
    range : (float, float) or None
        Inclusive hard bounds (each element of a list).
    choices : tuple of str
        Allowed values of a string parameter.
    min_length, max_length : int, int or None
        Allowed list lengths.
    rules : str
        Cross-parameter constraints in words (checked by ``ControllerConfig.validate``).
    read_only : bool
        True where the node cannot change it while running.
    """

    name: str
    type: type
    default: Any
    doc: str
    units: str = ""
    range: tuple[float, float] | None = None
    choices: tuple[str, ...] = ()
    min_length: int = 0
    max_length: int | None = None
    rules: str = ""
    read_only: bool = False

    def constraint_text(self) -> str:
        """Range, choices, lengths and rules in words."""
        return constraint_text(self.range, self.choices, self.min_length, self.max_length,
                               self.rules)


def format_bound(x: float) -> str:
    """A range bound as the tables print it: integers whole, floats ``%g``, ``inf``."""
    if isinstance(x, int):
        return str(x)
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:g}"



def constraint_text(range_: tuple[float, float] | None = None, choices: tuple[str, ...] = (),
                    min_length: int = 0, max_length: int | None = None, rules: str = "") -> str:
    """A parameter's constraints in words (descriptors and tables of every node use it).

    >>> constraint_text((0.0, 1e4), rules="< rate_hz/2")
    'in [0, 10000]; < rate_hz/2'
    """
    parts = []
    if range_ is not None:
        parts.append(f"in [{format_bound(range_[0])}, {format_bound(range_[1])}]")
    if choices:
        parts.append("one of " + ", ".join(choices))
    if max_length is not None and max_length == min_length:
        parts.append(f"exactly {min_length} elements")
    elif min_length:
        parts.append(f"at least {min_length} element{'s' if min_length > 1 else ''}")
    if rules:
        parts.append(rules)
    return "; ".join(parts)


P = Parameter
#: the controller's parameters, in the order of the YAML and the parameter table
CONTROLLER_PARAMETERS: tuple[Parameter, ...] = (
    P("rate_hz", float, None, "controller rate; the phaser is discretized for it", "Hz",
      (1.0, 20000.0), read_only=True),
    P("mode", str, "variable", "compensator: the phaser in tandem (variable, fixed, hilbert, "
      "pd), none (gain_only), the phaser on the feed-forward only (feedforward_fixed, "
      "feedforward_variable), or the inverse-Preisach feed-forward with no / a fixed / a "
      "variable phaser on the feedback path", choices=CONFIG_MODES,
      rules="inverse_preisach* modes need model_file"),
    P("loop_gain", float, 0.0, "proportional loop gain K", "command/output", (0.0, 1e6)),
    P("integral_hz", float, 0.0, "PI corner: integral term K 2 pi f integral(e); 0 = no "
      "integral action", "Hz", (0.0, 1e4), rules="< rate_hz/2"),
    P("feedforward_gain", float, 0.0, "feed-forward gain kff (about 1 / plant gain in band)",
      "command/output", (-1e6, 1e6)),
    P("band_hz", list, (0.1, 10.0), "operational band [f1, f2] of the phaser", "Hz",
      (1e-6, 1e5), min_length=2, max_length=2, rules="0 < f1 < f2 < rate_hz/2"),
    P("order", int, 4, "lead order (zero/pole pairs)", "", (1, 16)),
    P("refine", bool, True, "least-squares refinement of the lead roots"),
    P("angle_deg", float, 0.0, "fixed phaser angle, positive = lead", "deg", _ANGLE),
    P("table_amplitudes", list, (1.0,), "variable phaser: peak magnitudes of the scheduling "
      "signal, increasing", "output units (magnitude_source reference), else input units",
      (0.0, 1e6), min_length=1, rules="strictly increasing"),
    P("table_angles_deg", list, (0.0,), "variable phaser: angle at each table amplitude",
      "deg", _ANGLE, min_length=1, rules="same length as table_amplitudes (change both with "
      "set_parameters_atomically); mode variable needs >= 2"),
    P("magnitude_estimator", str, "loop", "loop: half peak-to-peak of the last two reversals; "
      "instantaneous: |m| (Fig. 20)", choices=ESTIMATORS),
    P("magnitude_source", str, "reference", "signal whose magnitude selects the angle: the "
      "set point r, the phaser input, or the command", choices=MAGNITUDE_SOURCES),
    P("estimator_dead_band", float, 0.0, "reversal dead band of the loop estimator",
      "units of magnitude_source", (0.0, 1e6)),
    P("interpolation", str, "pchip", "angle over amplitude between table entries",
      choices=INTERPOLATIONS),
    P("command_min", float, -1.0, "actuator driver's lower limit", "input units", (-1e6, 1e6),
      rules="< command_max"),
    P("command_max", float, 1.0, "actuator driver's upper limit", "input units", (-1e6, 1e6),
      rules="> command_min"),
    P("rolloff_hz", float, 0.0, "roll-off on the feedback correction; 0 = none", "Hz",
      (0.0, 1e4), rules="< rate_hz/2"),
    P("rolloff_order", int, 2, "roll-off order", "", (1, 2)),
    P("anti_windup", bool, True, "conditional integration while saturated"),
    P("pd_frequency_hz", float, 1.0, "design frequency of the PD phaser", "Hz", (1e-6, 1e4),
      rules="< rate_hz/2"),
    P("hilbert_numtaps", int, 0, "FIR length of the Hilbert phaser; 0 = the smallest meeting "
      "band_hz", "", (0, 16383), rules="odd >= 3, or 0"),
    P("integral_leak_hz", float, 0.0, "leak of the integrator; 0 = pure integrator", "Hz",
      (0.0, 1e4), rules="< integral_hz when integral_hz > 0"),
    P("notch_hz", float, 0.0, "notch on the feedback correction (the resonance); 0 = none", "Hz",
      (0.0, 1e4), rules="< rate_hz/2"),
    P("notch_zero_damping", float, 0.05, "damping of the notch's zeros", "", (0.0, 10.0),
      rules="< notch_pole_damping"),
    P("notch_pole_damping", float, 0.7, "damping of the notch's poles", "", (1e-6, 10.0),
      rules="> notch_zero_damping"),
    P("lag_hz", float, 0.0, "lag compensator zero on the feedback correction; 0 = none", "Hz",
      (0.0, 1e4), rules="< rate_hz/2"),
    P("lag_ratio", float, 10.0, "lag compensator's low-frequency boost", "", (1.0, 1e6),
      rules="> 1"),
    P("model_file", str, "", "Preisach model for the inverse_preisach modes (the "
      ".identification.json phaser-ros identify writes); empty = none",
      rules="read and checked whenever set"),
)
del P

#: name -> Parameter
SPEC: dict[str, Parameter] = {p.name: p for p in CONTROLLER_PARAMETERS}


def check_value(p: Parameter, value: Any) -> Any:
    """``value`` converted to ``p``'s type and checked against its range, choices, lengths.

    Lists become tuples of floats.  Raises ``ValueError`` naming the
    parameter and the value; never clamps.
    """
    name = p.name
    if p.type is bool:
        if not isinstance(value, (bool, int)) or value not in (0, 1):
            raise ValueError(f"{name} must be true or false, got {value!r}")
        return bool(value)
    if p.type is str:
        if not isinstance(value, str):
            raise ValueError(f"{name} must be a string, got {value!r}")
        if p.choices and value not in p.choices:
            raise ValueError(f"{name} must be one of {p.choices}, got {value!r}")
        return value
    if p.type is list:
        try:
            items = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a list of numbers, got {value!r}") from None
        if len(items) < p.min_length or (p.max_length is not None and len(items) > p.max_length):
            want = (f"exactly {p.min_length}" if p.max_length == p.min_length
                    else f"at least {p.min_length}")
            raise ValueError(f"{name} must have {want} elements, got {len(items)}")
        for v in items:
            _in_range(p, v, items)
        return items
    if p.type is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
            raise ValueError(f"{name} must be an integer, got {value!r}")
        value = int(value)
    else:
        if isinstance(value, bool):
            raise ValueError(f"{name} must be a real number, got {value!r}")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a real number, got {value!r}") from None
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
    _in_range(p, value, value)
    return value


def ros_value(p: Parameter, value: Any) -> Any:
    """``value`` as the plain Python value of ``p``'s ROS type (a list of floats for lists)."""
    if p.type is list:
        return [float(v) for v in value]
    return p.type(value)


def _in_range(p: Parameter, v: float, shown: Any) -> None:
    if not math.isfinite(v):
        raise ValueError(f"{p.name} must be finite, got {shown!r}")
    if p.range is not None and not p.range[0] <= v <= p.range[1]:
        raise ValueError(f"{p.name} must lie in [{format_bound(p.range[0])}, {format_bound(p.range[1])}], "
                         f"got {shown!r}")
