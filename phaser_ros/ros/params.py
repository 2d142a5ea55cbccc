"""Parameter declaration with descriptors, and validated live changes.

Each node lists its parameters as :class:`ParamSpec` entries (name, default,
description with units, range, read-only flag, allowed choices). The helper
declares them with a full ``ParameterDescriptor`` so that rclpy itself
enforces the type (no dynamic typing), the numeric range
(``FloatingPointRange`` / ``IntegerRange``) and ``read_only``.

:class:`LiveParameters` adds what rclpy cannot check: allowed string choices,
finite array elements, and the node's cross-checks (band edges crossed, an
unstable variable-phaser table ...). The node gives it a ``build`` function
that turns a complete, candidate parameter dictionary into whatever object the
node runs (a new signal generator) or a validated description of it (the
controller's configuration). ``build`` runs inside the on-set callback; if it
raises ``ValueError`` the change is refused with that message as the reason.
Only if every check passed does rclpy store the values, and only then
(post-set callback) is the built object handed to the node's ``apply``
function.

What a successful reply promises depends on the parameter. For most, the
change is in force when the reply is sent. For the controller's design
parameters the reply means *accepted, building*: the checks passed, the new
controller is being designed in a worker process (seconds), the running one
stays in force meanwhile, and a design that then fails sets the parameters
back (a second parameter event on ``/parameter_events``). The reply itself
cannot say which (rclpy keeps no ``reason`` on a successful result); the
outcome of every design is in ``/diagnostics`` (``controller: design``: the
design in progress, then its parameters and ``in force`` or ``failed:
<reason>``). So the server and the running filter disagree only while a
design is in progress, and ``controller: design`` says so.

While the node is unconfigured (lifecycle, :mod:`phaser_ros.ros.base`)
changes are checked value by value only (:attr:`LiveParameters.live` is
false): the cross-checks and the build run at ``configure``, which refuses
an inconsistent set with the reason, so a bad value can be fixed by setting
another.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from phaser_ros.core.parameters import SPEC as _CONFIG_SPEC
from phaser_ros.core.parameters import constraint_text, format_bound, ros_value

__all__ = ["ParamSpec", "declare_parameters", "LiveParameters", "spec_table", "as_parameter",
           "set_back_parameters"]

_TYPE_NAMES = {
    Parameter.Type.BOOL: "bool",
    Parameter.Type.INTEGER: "int",
    Parameter.Type.DOUBLE: "double",
    Parameter.Type.STRING: "string",
    Parameter.Type.DOUBLE_ARRAY: "double[]",
    Parameter.Type.INTEGER_ARRAY: "int[]",
    Parameter.Type.STRING_ARRAY: "string[]",
    Parameter.Type.BOOL_ARRAY: "bool[]",
}


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter.

    Parameters
    ----------
    name : str
        Parameter name (units in the name where there are units: ``rate_hz``).
    default : bool | int | float | str | sequence
        Default value; its Python type fixes the parameter type (a float
        default makes a ``double`` parameter, which then refuses integers).
    description : str
        One sentence; the units are appended from ``units``.
    units : str
        Units of the value (``"Hz"``, ``"s"``, ``"deg"``), empty if none.
    range : (float, float) or None
        Inclusive range, enforced by rclpy for scalar int/double parameters
        and by :meth:`check` for each element of array parameters.
    read_only : bool
        True where the value cannot change while the node runs.
    choices : tuple of str
        Allowed values of a string parameter (checked in the on-set callback).
    type : Parameter.Type or None
        Explicit type, needed only for an empty-list default.
    constraints : str
        Extra human-readable constraint text for the descriptor.
    """

    name: str
    default: Any
    description: str
    units: str = ""
    range: tuple[float, float] | None = None
    read_only: bool = False
    choices: tuple[str, ...] = ()
    type: Parameter.Type | None = None
    constraints: str = ""
    min_length: int = 0
    max_length: int | None = None

    @property
    def ptype(self) -> Parameter.Type:
        """The declared ROS parameter type."""
        if self.type is not None:
            return self.type
        return Parameter.Type.from_parameter_value(self.default)

    def constraint_text(self) -> str:
        """All constraints in words (for the descriptor and the docs)."""
        return constraint_text(self.range, self.choices, self.min_length, self.max_length,
                               self.constraints)

    def descriptor(self) -> ParameterDescriptor:
        """A ``ParameterDescriptor`` carrying type, description, range, read-only."""
        desc = self.description
        if self.units:
            desc = f"{desc} [{self.units}]"
        d = ParameterDescriptor(
            name=self.name,
            type=self.ptype.value,
            description=desc,
            additional_constraints=self.constraint_text(),
            read_only=self.read_only,
            dynamic_typing=False,
        )
        if self.range is not None:
            lo, hi = self.range
            if self.ptype == Parameter.Type.DOUBLE:
                d.floating_point_range = [
                    FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
                ]
            elif self.ptype == Parameter.Type.INTEGER:
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
        return d

    def check(self, value: Any) -> str | None:
        """Return a reason string if ``value`` is invalid, else None.

        Covers what rclpy's descriptor does not: string choices, array length,
        finite array elements and their range, finite scalar doubles without a
        declared range.
        """
        t = self.ptype
        if t == Parameter.Type.STRING and self.choices and value not in self.choices:
            return (f"{self.name}={value!r} is not one of {', '.join(self.choices)}")
        if t == Parameter.Type.DOUBLE and not math.isfinite(value):
            return f"{self.name}={value!r} is not finite"
        if t in (Parameter.Type.DOUBLE_ARRAY, Parameter.Type.INTEGER_ARRAY):
            n = len(value)
            if n < self.min_length or (self.max_length is not None and n > self.max_length):
                want = (f"{self.min_length}" if self.max_length == self.min_length
                        else f"{self.min_length}..{self.max_length or 'any'}")
                return f"{self.name} has {n} elements, needs {want}"
            for i, v in enumerate(value):
                if not math.isfinite(v):
                    return f"{self.name}[{i}]={v!r} is not finite"
                if self.range is not None and not (self.range[0] <= v <= self.range[1]):
                    return (f"{self.name}[{i}]={v!r} is out of range "
                            f"[{format_bound(self.range[0])}, {format_bound(self.range[1])}]")
        return None




def _plain(value: Any) -> Any:
    """Arrays from rclpy (array.array / list) -> plain lists of Python scalars."""
    if isinstance(value, (list, tuple)) or hasattr(value, "typecode"):
        return list(value)
    return value


def declare_parameters(node: Node, specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """Declare ``specs`` on ``node`` and return ``{name: value}`` after overrides.

    Raises
    ------
    ValueError
        If an override (``--ros-args -p``, a YAML file) has the wrong type, is
        out of range, or fails :meth:`ParamSpec.check`; the message names the
        parameter and the value.
    """
    values: dict[str, Any] = {}
    for spec in specs:
        try:
            p = node.declare_parameter(spec.name, spec.default, spec.descriptor())
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            hint = ""
            if spec.ptype == Parameter.Type.DOUBLE:
                hint = " (a double parameter: write 1000.0, not 1000)"
            raise ValueError(f"parameter {spec.name!r}: {exc}{hint}") from exc
        value = _plain(p.value)
        reason = spec.check(value)
        if reason is not None:
            raise ValueError(f"parameter {reason}")
        values[spec.name] = value
    return values


class LiveParameters:
    """Declared parameters whose live changes are validated, built, then applied.

    Parameters
    ----------
    node : rclpy.node.Node
        The node owning the parameters.
    specs : sequence of ParamSpec
        The parameters to declare.
    build : callable(values: dict, changed: set[str]) -> object, optional
        Builds the object the node will run from a *complete* candidate
        parameter dictionary. Raises ``ValueError`` to refuse the change
        (its message becomes the ``SetParametersResult.reason``). Called once at
        construction (``changed`` = all names) so the initial configuration is
        checked the same way; its result is :attr:`initial`.
    apply : callable(built: object, values: dict, changed: set[str]), optional
        Called after rclpy stored the new values (post-set callback) with the
        object ``build`` returned for exactly those values.
    build_initial : bool
        Build the initial values in the constructor (a ``ValueError`` then
        propagates); False for a managed node, which builds at ``configure``
        (:meth:`build_all`) and starts with :attr:`live` false.

    Attributes
    ----------
    values : dict
        The parameter values currently in force (always equal to the server's).
    initial : object
        What ``build`` returned for the initial values (None without ``build_initial``).
    live : bool
        True: changes are cross-checked and built (``build``) and applied
        (``apply``); False (an unconfigured node): checked value by value and
        stored only.
    """

    def __init__(
        self,
        node: Node,
        specs: Sequence[ParamSpec],
        build: Callable[[dict, set], Any] | None = None,
        apply: Callable[[Any, dict, set], None] | None = None,
        build_initial: bool = True,
    ) -> None:
        self._node = node
        self.specs = {s.name: s for s in specs}
        self._build = build
        self._apply = apply
        self.values = declare_parameters(node, specs)
        self.live = bool(build_initial)
        self.initial = (build(dict(self.values), set(self.values))
                        if build and build_initial else None)
        self._pending: tuple[dict, set, Any] | None = None
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._on_post_set)

    def __getitem__(self, name: str) -> Any:
        return self.values[name]

    def build_all(self) -> Any:
        """Cross-check and build the values in force (``configure``); ``ValueError`` refuses."""
        if self._build is None:
            return None
        return self._build(dict(self.values), set(self.values))

    def _on_set(self, params: Iterable[Parameter]) -> SetParametersResult:
        candidate = dict(self.values)
        changed: set[str] = set()
        for p in params:
            spec = self.specs.get(p.name)
            if spec is None:  # e.g. use_sim_time: not ours, nothing to build
                continue
            value = _plain(p.value)
            reason = spec.check(value)
            if reason is not None:
                return SetParametersResult(successful=False, reason=reason)
            candidate[p.name] = value
            changed.add(p.name)
        built = None
        if changed and self._build is not None and self.live:
            try:
                built = self._build(candidate, changed)
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        self._pending = (candidate, changed, built, self.live)
        return SetParametersResult(successful=True)

    def _on_post_set(self, params: Iterable[Parameter]) -> None:
        pending, self._pending = self._pending, None
        if pending is None:
            return
        candidate, changed, built, live = pending
        self.values = candidate
        if changed and live and self._apply is not None:
            self._apply(built, candidate, changed)


def spec_table(specs: Sequence[ParamSpec], node: str = "") -> str:
    """A Markdown table of ``specs`` (for docs/parameters.md)."""
    rows = ["| node | parameter | type | default | units | constraints | live | description |",
            "|---|---|---|---|---|---|---|---|"]
    for s in specs:
        default = s.default
        if isinstance(default, str):
            default = f"`{default!r}`"
        elif isinstance(default, bool):
            default = "true" if default else "false"
        elif isinstance(default, float):
            default = f"{default:.6g}"
        elif isinstance(default, (list, tuple)):
            default = "[" + ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v)
                                      for v in default) + "]"
        cells = [node, f"`{s.name}`", _TYPE_NAMES.get(s.ptype, s.ptype.name), str(default),
                 s.units, s.constraint_text(), "no" if s.read_only else "yes", s.description]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows)


def as_parameter(name: str, value: Any) -> Any:
    """A ``ControllerConfig`` field's value as the ROS parameter value of the same name.

    The plain Python value of the parameter's ROS type
    (:func:`phaser_ros.core.parameters.ros_value`: a list of floats for the
    tables, a float for a double written as an int).
    """
    return ros_value(_CONFIG_SPEC[name], value)


def set_back_parameters(running, attempted, names: Iterable[str],
                        prefix: str = "") -> list[Parameter]:
    """The parameters that set a failed design's values back to the running controller's.

    Parameters
    ----------
    running, attempted : ControllerConfig
        The configuration in force and the one whose design failed.
    names : iterable of str
        The design parameters to compare (ControllerConfig field names).
    prefix : str
        Prepended to each name (``'x.'``: a channel's parameters).

    Returns
    -------
    list of rclpy.parameter.Parameter
        One per field that differs, for ``set_parameters_atomically``.
    """
    return [Parameter(prefix + n, value=as_parameter(n, getattr(running, n)))
            for n in names if getattr(running, n) != getattr(attempted, n)]
