"""The paper's design procedure (Sec. VIII-C) -> a controller configuration.

Cruz-Hernández & Hayward (2001) design a phase controller in four steps:

1. obtain Bode plots of the transducer for several input amplitudes;
2. read the phase lag(s) in the quasistatic range (flat phase);
3. select an operational band and an implementation: FIR Hilbert
   transformer for a small band, PD for one frequency, phase lead otherwise
   (trade filter order against phase and gain accuracy);
4. select the loop gain as high as control authority and phase margin allow.

:func:`design_controller` does exactly that from a
:class:`~phaser_ros.core.identification.FrequencyResponse` and the
actuator's limits, and returns a :class:`ControllerConfig`: a flat record
that :func:`make_controller` turns into a running
:class:`~phaser_ros.core.control.PhaserController`, and that
:meth:`ControllerConfig.to_ros_params` / :meth:`ControllerConfig.write_yaml`
turn into a ROS 2 parameter file for the controller node.

name                     type       meaning (units)
=======================  =========  ==========================================
``rate_hz``              double     controller rate (Hz); the phaser is
                                    discretized for it
``mode``                 string     ``variable`` | ``fixed`` | ``hilbert`` |
                                    ``pd`` | ``gain_only`` |
                                    ``inverse_preisach`` (inverse-model
                                    feed-forward, no phaser) |
                                    ``inverse_preisach_fixed`` /
                                    ``inverse_preisach_variable`` (the same
                                    with the phaser on the feedback path) |
                                    ``feedforward_fixed`` /
                                    ``feedforward_variable`` (the phaser on
                                    the feed-forward only, the feedback
                                    loop that of ``gain_only``)
``loop_gain``            double     proportional gain K (command units per
                                    output unit), >= 0
``integral_hz``          double     PI corner: integral term K·2π·f·∫e (Hz);
                                    0 = no integral action
``feedforward_gain``     double     kff, command units per output unit
                                    (≈ 1 / plant gain in band)
``band_hz``              double[2]  operational band [f1, f2] of the phaser (Hz)
``order``                int        lead order (zero/pole pairs)
``refine``               bool       least-squares refinement of the lead roots
``angle_deg``            double     fixed phaser angle, positive = lead (deg)
``table_amplitudes``     double[]   variable phaser: peak magnitudes of the
                                    scheduling signal, increasing -- output
                                    units (``g(A_j)·A_j``) when
                                    ``magnitude_source`` is ``reference``,
                                    input units (A_j) otherwise
``table_angles_deg``     double[]   variable phaser: angles θ_j at A_j (deg)
``magnitude_estimator``  string     ``loop`` (half peak-to-peak of the last two
                                    reversals) | ``instantaneous`` (|m|, Fig. 20)
``magnitude_source``     string     signal whose magnitude selects the angle:
                                    ``reference`` (the set point r) |
                                    ``input`` (the phaser input) | ``command``
``estimator_dead_band``  double     reversal dead band of the loop estimator
                                    (input units)
``interpolation``        string     ``pchip`` | ``linear`` (angle over amplitude)
``command_min``          double     actuator driver's lower limit (input units)
``command_max``          double     actuator driver's upper limit (input units)
``rolloff_hz``           double     roll-off low-pass on the feedback
                                    correction (Hz); 0 = none
``rolloff_order``        int        1 or 2
``anti_windup``          bool       conditional integration while saturated
``pd_frequency_hz``      double     design frequency of the PD phaser (Hz)
``hilbert_numtaps``      int        FIR length of the Hilbert phaser (odd;
                                    0 = smallest meeting the band)
``integral_leak_hz``     double     leak ``fl`` of the integrator (Hz):
                                    ``C = K (1 + 2π fi / (s + 2π fl))``;
                                    0 = pure integrator (PI); with integral
                                    action ``fl < fi`` (else the "integral"
                                    is a low-pass with a DC boost below 2)
``notch_hz``             double     notch on the feedback correction at an
                                    identified resonance (Hz); 0 = none
``notch_zero_damping``   double     damping of the notch's zeros (that of
                                    the resonance), >= 0
``notch_pole_damping``   double     damping of the notch's poles, > the
                                    zeros' (depth ``ζz/ζp``)
``lag_hz``               double     lag compensator on the feedback
                                    correction: its zero (Hz); 0 = none
``lag_ratio``            double     its low-frequency boost ``β`` > 1 (pole
                                    at ``lag_hz/β``, unit DC gain)
``model_file``           string     Preisach model for the ``inverse_preisach*``
                                    modes: the ``.identification.json`` that
                                    ``phaser-ros identify`` writes beside the
                                    YAML (or a model JSON); "" = none
=======================  =========  ==========================================

ROS parameters
--------------
The controller node reads exactly the keys of
:data:`phaser_ros.core.parameters.CONTROLLER_PARAMETERS` -- names, types,
units, ranges and meanings are written there once (docs/parameters.md's table is
generated from it).  Every value is typed as listed (a ``double`` never
receives an integer in the YAML: ``1.0``, not ``1``); no list is empty.
The integrator is ``C = K (1 + 2 pi fi / (s + 2 pi fl))`` with
``fi = integral_hz``, ``fl = integral_leak_hz`` (``fl < fi``: else the
"integral" is a low-pass with a DC boost below 2).

A node builds its controller with
``make_controller(ControllerConfig.from_ros_params(params))``; the
configuration validates itself (``ValueError`` naming the value), so a
parameter change can be checked before it is applied.

Example
-------
>>> cfg = ControllerConfig(rate_hz=1000.0, mode="fixed", loop_gain=0.5,
...                        feedforward_gain=0.9, band_hz=(0.1, 10.0), angle_deg=2.5,
...                        command_min=-5.0, command_max=5.0)
>>> cfg.to_ros_params()["controller"]["ros__parameters"]["band_hz"]
[0.1, 10.0]
>>> ctl = make_controller(cfg)
>>> round(ctl.step(0.0, 0.0), 12)
0.0
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import Any, Mapping, Sequence

import numpy as np

from .checks import finite
from .control import FEEDFORWARD_MODES, PhaserController
from .parameters import (CONFIG_MODES, CONTROLLER_PARAMETERS, INVERSE_MODES,  # noqa: F401
                         check_value, ros_value)

__all__ = [
    "ControllerConfig",
    "ROS_PARAMETERS",
    "make_phaser",
    "make_notch",
    "make_lag",
    "make_controller",
    "load_model",
    "CONFIG_MODES",
    "INVERSE_MODES",
    "NODE_PARAMETER_NAMES",
    "phaser_mode",
    "loop_phaser_mode",
    "design_controller",
    "loop_margins",
    "plant_rows",
]

#: parameter name -> (python type, units, one-line description), from the one
#: specification (:data:`~phaser_ros.core.parameters.CONTROLLER_PARAMETERS`)
ROS_PARAMETERS: dict[str, tuple[type, str, str]] = {
    p.name: (p.type, p.units, p.doc) for p in CONTROLLER_PARAMETERS}


def phaser_mode(mode: str) -> str:
    """The phaser a mode uses: ``'gain_only'`` (none), ``'fixed'``, ``'variable'``, ..."""
    if mode == "inverse_preisach":
        return "gain_only"
    if mode in INVERSE_MODES:
        return mode[len("inverse_preisach_"):]
    if mode in FEEDFORWARD_MODES:
        return mode[len("feedforward_"):]
    return mode


def loop_phaser_mode(mode: str) -> str:
    """The phaser *inside the feedback loop* of a mode (``'gain_only'``: none).

    As :func:`phaser_mode`, except for the ``feedforward_*`` modes, whose
    phaser acts on the feed-forward only: their loop is ``gain_only``'s.
    """
    return "gain_only" if mode in FEEDFORWARD_MODES else phaser_mode(mode)

#: the controller node's own parameters (not the controller's design): a
#: parameter file for the node may hold them beside the design
#: (``phaser_ros.nodes.controller.NODE_PARAMETERS``, checked by the node tests)
NODE_PARAMETER_NAMES = (
    "setpoint_min", "setpoint_max", "displacement_timeout_s", "safe_command",
    "reference_timeout_s", "reference_timeout_action", "start_enabled", "spin_us", "phase_us",
    "input_mode", "feedback_wait_us", "rt_priority", "loop_cpu", "diagnostics_period_s",
    "use_sim_time", "stale_hold_s", "feedback_timeout_action", "autostart",
    "process_nice")

class _ConfigMethods:
    """Validation and conversions of :class:`ControllerConfig` (its fields come from the spec)."""

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------ validation
    def validate(self) -> None:
        """Check every field; raise ``ValueError`` naming the offending value.

        Each value against its own type, range, choices and lengths
        (:func:`~phaser_ros.core.parameters.check_value`), then the rules that
        involve several parameters (the spec's ``rules``).
        """
        for p in CONTROLLER_PARAMETERS:
            setattr(self, p.name, check_value(p, getattr(self, p.name)))
        nyq = self.rate_hz / 2.0
        for name in ("integral_hz", "integral_leak_hz", "rolloff_hz", "notch_hz", "lag_hz"):
            if not getattr(self, name) < nyq:
                raise ValueError(f"{name} must lie in [0, rate_hz/2) (0 = none), "
                                 f"got {getattr(self, name)!r}")
        if not self.pd_frequency_hz < nyq:
            raise ValueError(f"pd_frequency_hz must lie in (0, rate_hz/2), "
                             f"got {self.pd_frequency_hz!r}")
        f1, f2 = self.band_hz
        if not 0.0 < f1 < f2:
            raise ValueError(f"band_hz must satisfy 0 < f1 < f2, got {self.band_hz!r}")
        if f2 >= nyq:
            raise ValueError(f"band_hz upper edge {f2!r} Hz must be below rate_hz/2 = {nyq!r} Hz")
        amps, angs = self.table_amplitudes, self.table_angles_deg
        if len(amps) != len(angs):
            raise ValueError(
                f"table_amplitudes ({len(amps)}) and table_angles_deg ({len(angs)}) must be "
                "non-empty and of equal length")
        if any(b <= a for a, b in zip(amps, amps[1:])):
            raise ValueError(f"table_amplitudes must be >= 0 and strictly increasing, got {amps!r}")
        if phaser_mode(self.mode) == "variable" and len(amps) < 2:
            raise ValueError("mode 'variable' needs at least two table entries, got "
                             f"{len(amps)}")
        if not self.command_min < self.command_max:
            raise ValueError(f"command_min {self.command_min!r} must be < command_max "
                             f"{self.command_max!r}")
        n = self.hilbert_numtaps
        if n != 0 and (n < 3 or n % 2 == 0):
            raise ValueError(f"hilbert_numtaps must be 0 (auto) or an odd integer >= 3, got {n!r}")
        if self.integral_hz > 0.0 and not self.integral_leak_hz < self.integral_hz:
            raise ValueError(f"integral_leak_hz {self.integral_leak_hz!r} must be < integral_hz "
                             f"{self.integral_hz!r} (a leak at or above the corner turns the "
                             "integral into a low-pass with a DC boost below 2)")
        if not self.notch_pole_damping > self.notch_zero_damping:
            raise ValueError(f"notch_pole_damping {self.notch_pole_damping!r} must exceed "
                             f"notch_zero_damping {self.notch_zero_damping!r}")
        if not self.lag_ratio > 1.0:
            raise ValueError(f"lag_ratio must be > 1, got {self.lag_ratio!r}")

    # ------------------------------------------------------------ conversions
    def replace(self, **changes: Any) -> "ControllerConfig":
        """Return a validated copy with some fields changed (``notes`` copied)."""
        notes = dict(self.notes)
        notes.update(changes.pop("notes", {}) or {})
        return dataclasses.replace(self, notes=notes, **changes)

    def to_ros_params(self, node_name: str = "controller") -> dict[str, Any]:
        """Return ``{node_name: {'ros__parameters': {...}}}`` (plain Python types)."""
        if not node_name or not node_name.replace("_", "").replace("/", "").isalnum():
            raise ValueError(f"node_name must be a ROS node name, got {node_name!r}")
        params = {p.name: ros_value(p, getattr(self, p.name)) for p in CONTROLLER_PARAMETERS}
        return {node_name: {"ros__parameters": params}}

    @classmethod
    def from_ros_params(cls, params: Mapping[str, Any], node_name: str = "controller",
                        ignore: Any = None) -> "ControllerConfig":
        """Build a config from a parameter mapping.

        Accepts the flat ``{name: value}`` dictionary, the nested
        ``{node: {'ros__parameters': {...}}}`` form of :meth:`to_ros_params`,
        and a whole ROS 2 parameter file for several nodes (as
        ``--params-file`` takes it): the sections for ``node_name`` (also
        written ``/node_name``) and the wildcard ``/**`` are merged, the
        node-specific one last.  Keys in ``ignore`` (default: the controller
        node's own parameters, :data:`NODE_PARAMETER_NAMES`) are skipped when
        the mapping is a parameter file; other unknown keys raise
        ``ValueError``; missing keys take the defaults.
        """
        if not isinstance(params, Mapping):
            raise ValueError(f"parameters must be a mapping, got {type(params).__name__}")
        sections = {k: v for k, v in params.items()
                    if isinstance(v, Mapping) and "ros__parameters" in v}
        from_file = bool(sections)
        if from_file:
            merged: dict[str, Any] = {}
            found = False
            for key in ("/**", node_name, "/" + node_name.lstrip("/")):
                sec = sections.get(key)
                if sec is not None:
                    found = True
                    inner = sec["ros__parameters"]
                    if not isinstance(inner, Mapping):
                        raise ValueError(f"section {key!r}: ros__parameters must be a mapping")
                    merged.update(inner)
            if not found:
                if len(sections) == 1:  # one node's file under another name (identify's YAML)
                    merged = dict(next(iter(sections.values()))["ros__parameters"])
                else:
                    raise ValueError(f"no {node_name!r} section in the parameter file "
                                     f"(sections: {sorted(sections)})")
            skip = set(NODE_PARAMETER_NAMES if ignore is None else ignore)
            params = {k: v for k, v in merged.items() if k not in skip}
        unknown = sorted(set(params) - set(ROS_PARAMETERS))
        if unknown:
            raise ValueError(f"unknown controller parameter(s): {unknown}")
        kwargs = {}
        for name, value in params.items():
            if ROS_PARAMETERS[name][0] is list:
                try:
                    value = tuple(float(v) for v in value)
                except (TypeError, ValueError):
                    raise ValueError(f"{name} must be a list of numbers, got {value!r}") from None
            kwargs[name] = value
        if "rate_hz" not in kwargs:
            raise ValueError("rate_hz is required")
        return cls(**kwargs)

    def to_yaml(self, node_name: str = "controller") -> str:
        """Return the ROS 2 parameter YAML text (notes as comments)."""
        doc = self.to_ros_params(node_name)
        lines = ["# phaser_ros controller parameters (phaser_ros.core.design)"]
        for key in sorted(self.notes):
            lines.append(f"# {key}: {_note_text(self.notes[key])}")
        lines.append(f"{node_name}:")
        lines.append("  ros__parameters:")
        for name, value in doc[node_name]["ros__parameters"].items():
            units = ROS_PARAMETERS[name][1]
            comment = f"  # {units}" if units else ""
            lines.append(f"    {name}: {_yaml_value(value)}{comment}")
        return "\n".join(lines) + "\n"

    def write_yaml(self, path: Any, node_name: str = "controller") -> None:
        """Write :meth:`to_yaml` to ``path``."""
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(self.to_yaml(node_name))


def _field(p) -> tuple:
    if p.default is None:
        return (p.name, p.type)
    return (p.name, p.type, field(default=p.default))


#: A complete controller configuration (what the controller node runs): one field per
#: :data:`~phaser_ros.core.parameters.CONTROLLER_PARAMETERS` entry (same names, units and
#: defaults; ``rate_hz`` required), validated on construction; ``notes`` holds the
#: design's bookkeeping (margins, limiting factor, identified lags), written into the
#: YAML as comments only, never as parameters.
ControllerConfig = dataclasses.make_dataclass(
    "ControllerConfig",
    [_field(p) for p in CONTROLLER_PARAMETERS]
    + [("notes", dict, field(default_factory=dict, compare=False))],
    bases=(_ConfigMethods,), namespace={"__module__": __name__})
ControllerConfig.__doc__ = """A complete controller configuration (what the controller node runs).

Fields: the parameters of :data:`phaser_ros.core.parameters.CONTROLLER_PARAMETERS`
(same names, units, defaults; ``rate_hz`` required), checked on construction
(``ValueError`` naming the value); ``notes``: the design's bookkeeping (margins,
limiting factor, identified lags), written into the YAML as comments only.
"""


def _yaml_float(v: float) -> str:
    text = repr(float(v))
    if "e" in text and "." not in text.split("e")[0]:
        mant, exp = text.split("e")
        text = f"{mant}.0e{exp}"  # YAML 1.1 needs a dot for a float
    if text in ("inf", "-inf", "nan"):
        raise ValueError(f"cannot write a non-finite float {v!r} as a ROS parameter")
    return text


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return _yaml_float(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_value(v) for v in value) + "]"
    text = str(value)
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _note_text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_note_text(v) for v in value) + "]"
    return str(value).replace("\n", " ")


# ---------------------------------------------------------------------------
# config -> running objects
# ---------------------------------------------------------------------------
def make_phaser(config: ControllerConfig, mode: str | None = None) -> Any:
    """Build the streaming phaser a configuration describes (None for ``gain_only``).

    Parameters
    ----------
    config : ControllerConfig
    mode : str, optional
        Override ``config.mode``; an ``inverse_preisach*`` mode gives the
        phaser of its feedback path (:func:`phaser_mode`).
    """
    from .phasers import HilbertPhaser, LeadPhaser, PDPhaser
    from .variable_phaser import VariablePhaser

    mode = config.mode if mode is None else mode
    if mode not in CONFIG_MODES:
        raise ValueError(f"mode must be one of {CONFIG_MODES}, got {mode!r}")
    mode = phaser_mode(mode)
    fs = config.rate_hz
    if mode == "gain_only":
        return None
    if mode == "fixed":
        return LeadPhaser(config.angle_deg, config.band_hz, config.order, fs, refine=config.refine)
    if mode == "pd":
        return PDPhaser(config.angle_deg, config.pd_frequency_hz, fs)
    if mode == "hilbert":
        if config.hilbert_numtaps:
            return HilbertPhaser(config.angle_deg, fs, numtaps=config.hilbert_numtaps)
        return HilbertPhaser(config.angle_deg, fs, band_hz=config.band_hz)
    return VariablePhaser((list(config.table_amplitudes), list(config.table_angles_deg)),
                          config.band_hz, config.order, fs,
                          estimator=config.magnitude_estimator,
                          interpolation=config.interpolation, refine=config.refine,
                          dead_band=config.estimator_dead_band)


def make_notch(config: ControllerConfig) -> Any:
    """The feedback notch of a configuration (None when ``notch_hz`` is 0)."""
    from .control import Notch

    if config.notch_hz <= 0.0:
        return None
    return Notch(config.notch_hz, config.rate_hz, config.notch_zero_damping,
                 config.notch_pole_damping)


def make_lag(config: ControllerConfig) -> Any:
    """The feedback lag compensator of a configuration (None when ``lag_hz`` is 0)."""
    from .control import Lag

    if config.lag_hz <= 0.0:
        return None
    return Lag(config.lag_hz, config.rate_hz, config.lag_ratio)


def make_inverse_controller(config: ControllerConfig, model: Any,
                            initial: str = "demagnetized") -> Any:
    """The loop of a configuration with inverse-model feed-forward.

    Parameters
    ----------
    config : ControllerConfig
        Its loop (gain, integral action, limits, roll-off, notch, lag). The
        feedback path's phaser is that of ``config.mode``
        (``inverse_preisach_fixed`` -> fixed, ``..._variable`` -> variable;
        any other mode: none).
    model : PreisachModel
        The model the feed-forward inverts.
    initial : str
        The inverse's starting memory (:data:`~phaser_ros.core.inverse.INITIAL_STATES`).

    Returns
    -------
    InverseFeedforwardController
        Reporting ``config.mode`` (``inverse_preisach`` for a non-inverse mode).

    Raises
    ------
    ValueError
        An inverse mode whose phaser is not none, fixed or variable.
    """
    from .inverse import InverseFeedforwardController, InversePreisach

    pm = phaser_mode(config.mode) if config.mode in INVERSE_MODES else "gain_only"
    if pm not in ("gain_only", "fixed", "variable"):
        raise ValueError(f"no inverse mode with the {pm!r} phaser")
    ctl = InverseFeedforwardController(
        InversePreisach(model, initial), config.loop_gain, config.rate_hz,
        phaser=make_phaser(config, pm), mode=pm, integral_hz=config.integral_hz,
        command_limits=(config.command_min, config.command_max),
        rolloff_hz=config.rolloff_hz if config.rolloff_hz > 0 else None,
        rolloff_order=config.rolloff_order, anti_windup=config.anti_windup,
        integral_leak_hz=config.integral_leak_hz, notch=make_notch(config),
        lag=make_lag(config))
    # the mode it reports (controller_state.mode): the configuration's
    ctl.mode = config.mode if config.mode in INVERSE_MODES else "inverse_preisach"
    return ctl


def load_model(path: Any) -> Any:
    """Read a :class:`~phaser_ros.core.inverse.PreisachModel` from a JSON file.

    Accepts the ``.identification.json`` that ``phaser-ros identify`` writes
    (key ``preisach_model``) or a bare :meth:`PreisachModel.to_dict`.

    Raises
    ------
    ValueError
        Unreadable file, no model in it, or a bad model (the message says which).
    """
    import json

    from .inverse import PreisachModel

    if not path:
        raise ValueError("no model_file given")
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError) as exc:
        raise ValueError(f"model_file {str(path)!r}: {exc}") from None
    if isinstance(data, Mapping) and "preisach_model" in data:
        data = data["preisach_model"]
    if not isinstance(data, Mapping) or not data:
        raise ValueError(f"model_file {str(path)!r} holds no Preisach model")
    try:
        return PreisachModel.from_dict(dict(data))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"model_file {str(path)!r}: bad Preisach model ({exc})") from None


def make_controller(config: ControllerConfig, mode: str | None = None, model: Any = None,
                    **overrides: Any) -> PhaserController:
    """Build the controller of a configuration.

    Parameters
    ----------
    config : ControllerConfig
    mode : str, optional
        Override ``config.mode`` (e.g. ``'gain_only'`` for the comparator: the
        same loop without the phaser).
    model : PreisachModel, optional
        For the ``inverse_preisach*`` modes; default read from
        ``config.model_file`` (:func:`load_model`).
    **overrides
        Other fields to change first (``magnitude_estimator='instantaneous'``,
        ``angle_deg=...``); validated like the config itself.

    Returns
    -------
    PhaserController
        An :class:`~phaser_ros.core.inverse.InverseFeedforwardController` for
        the inverse modes.
    """
    if mode is not None:
        overrides["mode"] = mode
    if overrides:
        config = config.replace(**overrides)
    if config.mode in INVERSE_MODES:
        if model is None:
            model = load_model(config.model_file)
        return make_inverse_controller(config, model)
    return PhaserController(
        make_phaser(config),
        config.loop_gain,
        config.rate_hz,
        integral_hz=config.integral_hz,
        feedforward_gain=config.feedforward_gain,
        command_limits=(config.command_min, config.command_max),
        rolloff_hz=config.rolloff_hz if config.rolloff_hz > 0 else None,
        rolloff_order=config.rolloff_order,
        mode=config.mode,
        magnitude_source=config.magnitude_source,
        anti_windup=config.anti_windup,
        integral_leak_hz=config.integral_leak_hz,
        notch=make_notch(config),
        lag=make_lag(config),
    )


# ---------------------------------------------------------------------------
# loop analysis
# ---------------------------------------------------------------------------
def loop_margins(loop_response: Any, f_hz: Any) -> dict[str, float]:
    """Stability margins of a sampled open loop ``L(f)`` given on a frequency grid.

    Parameters
    ----------
    loop_response : array_like of complex
        ``L`` at ``f_hz`` (the loop's own one-sample delay included).
    f_hz : array_like
        Strictly increasing frequencies (Hz), up to (near) Nyquist.

    Returns
    -------
    dict
        ``gain_margin`` (factor, ``inf`` when the phase never reaches -180 deg
        where the loop gain matters), ``phase_margin_deg`` (``inf`` when
        ``|L|`` never crosses 1), ``crossover_hz`` (first gain crossover, NaN
        if none), ``phase_crossover_hz`` (NaN if none) and
        ``sensitivity_peak`` ``max |1 / (1 + L)|``.

    Notes
    -----
    Crossings are located between grid points by linear interpolation in
    ``log f``; the phase is unwrapped along the grid, so the grid must be
    fine enough to follow it (a few hundred log-spaced points).
    """
    L = np.asarray(loop_response, dtype=complex)
    f = np.asarray(f_hz, dtype=float)
    if L.shape != f.shape or f.ndim != 1 or f.size < 2:
        raise ValueError(f"loop_response and f_hz must be 1-D of equal length >= 2, "
                         f"got {L.shape} and {f.shape}")
    if not (np.all(np.isfinite(L)) and np.all(np.isfinite(f))):
        raise ValueError("loop_response and f_hz must be finite")
    if np.any(np.diff(f) <= 0):
        raise ValueError("f_hz must be strictly increasing")
    mag = np.abs(L)
    ph = np.unwrap(np.angle(L))
    lf = np.log(np.maximum(f, 1e-300))
    # gain crossovers |L| = 1
    pm, fc = math.inf, math.nan
    s = np.sign(mag - 1.0)
    for i in np.flatnonzero(s[:-1] * s[1:] < 0):
        w = (1.0 - mag[i]) / (mag[i + 1] - mag[i])
        phi = ph[i] + w * (ph[i + 1] - ph[i])
        margin = 180.0 - abs(math.degrees((phi + math.pi) % (2 * math.pi) - math.pi))
        if margin < pm:
            pm = margin
        if math.isnan(fc):
            fc = float(math.exp(lf[i] + w * (lf[i + 1] - lf[i])))
    # phase crossovers arg L = -180 (mod 360)
    gm, fp = math.inf, math.nan
    q = (ph + math.pi) / (2 * math.pi)  # integer crossings of q <-> phase -180 mod 360
    k = np.floor(q)
    for i in np.flatnonzero(k[1:] != k[:-1]):
        target = max(k[i], k[i + 1])
        w = (target - q[i]) / (q[i + 1] - q[i])
        g = mag[i] + w * (mag[i + 1] - mag[i])
        if g > 0 and 1.0 / g < gm:
            gm = 1.0 / g
            fp = float(math.exp(lf[i] + w * (lf[i + 1] - lf[i])))
    sens = float(np.max(1.0 / np.maximum(np.abs(1.0 + L), 1e-300)))
    return {"gain_margin": float(gm), "phase_margin_deg": float(pm), "crossover_hz": fc,
            "phase_crossover_hz": fp, "sensitivity_peak": sens}


def _row_on_grid(f_data: np.ndarray, h: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Interpolate one measured row (complex) onto ``grid`` in log f.

    Below the first measured frequency the first value is held (quasistatic
    range); above the last one the row is undefined (NaN).
    """
    order = np.argsort(f_data)
    f_data, h = f_data[order], h[order]
    lg = np.log(np.maximum(np.abs(h), 1e-12))
    ph = np.unwrap(np.angle(h))
    x = np.log(f_data)
    xg = np.log(grid)
    out = np.exp(np.interp(xg, x, lg) + 1j * np.interp(xg, x, ph))
    out[grid > f_data[-1] * (1 + 1e-9)] = np.nan
    return out


def plant_rows(response: Any, loop_responses: Sequence[Any], amplitude: float,
               f_grid: Any) -> list[np.ndarray]:
    """Plant describing functions on ``f_grid``, one per identified amplitude, for the margins.

    One row per amplitude of the ``loop_responses`` runs (or of ``response``
    when there are none), ordered with the row nearest to ``amplitude``
    first.  A row is completed below its lowest measured frequency by
    ``response`` at ``amplitude`` (interpolated between its amplitudes: the
    quasistatic band) and above its highest one by its last value.  Each row
    is a smooth curve with well-defined margins.
    """
    grid = np.asarray(f_grid, dtype=float)
    base = _nominal_row(response, amplitude, grid)
    known = np.flatnonzero(~np.isnan(base))
    sources = list(loop_responses) if loop_responses else [response]
    rows, dist = [], []
    for resp in sources:
        f = np.asarray(resp.frequencies_hz, dtype=float)
        g = np.atleast_2d(np.asarray(resp.gain, dtype=float))
        p = np.atleast_2d(np.asarray(resp.phase_deg, dtype=float))
        for a, gi, pi in zip(np.atleast_1d(resp.amplitudes), g, p):
            row = _row_on_grid(f, gi * np.exp(1j * np.radians(pi)), grid)
            below = (grid < f.min() * (1 - 1e-9)) & ~np.isnan(base)
            row[below] = base[below]
            miss = np.isnan(row)
            if np.any(miss):
                ok_ = np.flatnonzero(~miss)
                row[miss] = row[ok_[-1]] if ok_.size else (base[known[-1]] if known.size else 0)
            rows.append(row)
            dist.append(abs(math.log(float(a) / amplitude)) if a > 0 else math.inf)
    order = np.argsort(dist, kind="stable")
    return [rows[i] for i in order]


def _nominal_row(response: Any, amplitude: float, grid: np.ndarray) -> np.ndarray:
    """Measured response interpolated at one input amplitude, on ``grid``."""
    amps = np.asarray(response.amplitudes, dtype=float)
    g = np.atleast_2d(np.asarray(response.gain, dtype=float))
    p = np.atleast_2d(np.asarray(response.phase_deg, dtype=float))
    if amps.size == 1:
        gi, pi = g[0], p[0]
    else:
        a = min(max(amplitude, amps[0]), amps[-1])
        gi = np.array([np.interp(a, amps, g[:, j]) for j in range(g.shape[1])])
        pi = np.array([np.interp(a, amps, p[:, j]) for j in range(p.shape[1])])
    return _row_on_grid(np.asarray(response.frequencies_hz, dtype=float),
                        gi * np.exp(1j * np.radians(pi)), grid)


def _lead_order(angles: Sequence[float], band: tuple[float, float], tol_deg: float) -> int:
    from .phasers import LEAD_TOLERANCE_DEG_PER_DEG

    decades = min(3, max(1, int(math.ceil(math.log10(band[1] / band[0]) - 1e-9))))
    worst = max(abs(a) for a in angles)
    orders = sorted(o for (o, d) in LEAD_TOLERANCE_DEG_PER_DEG if d == decades)
    for o in orders:
        if LEAD_TOLERANCE_DEG_PER_DEG[(o, decades)][1] * worst <= tol_deg:
            return o
    return orders[-1]


def _get(preset: Any, name: str, default: Any = None) -> Any:
    if preset is None:
        return default
    if isinstance(preset, Mapping):
        return preset.get(name, default)
    return getattr(preset, name, default)


# ---------------------------------------------------------------------------
# the design procedure, in pieces
# ---------------------------------------------------------------------------
def quasistatic_range(response: Any, band: tuple[float, float], amplitude: float,
                      flat_tol_deg: float = 1.0) -> tuple[float, float]:
    """Step 2's range: measured frequencies in ``band`` where the phase is flat.

    The run of in-band frequencies, from the lowest up, where the phase of
    the row nearest ``amplitude`` stays within ``flat_tol_deg`` of its value
    at the lowest one (the hallmark of hysteresis: a flat phase).
    """
    fr = np.asarray(response.frequencies_hz, dtype=float)
    amps = np.asarray(response.amplitudes, dtype=float)
    i0 = int(np.argmin(np.abs(amps - amplitude)))
    f1, f2 = band
    in_b = (fr >= f1 * (1 - 1e-9)) & (fr <= f2 * (1 + 1e-9))
    if not np.any(in_b):
        raise ValueError(f"no measured frequency inside band_hz={band!r}")
    fq = fr[in_b]
    pq = np.atleast_2d(np.asarray(response.phase_deg, dtype=float))[i0][in_b]
    srt = np.argsort(fq)
    fq, pq = fq[srt], pq[srt]
    n_flat = 1
    while n_flat < fq.size and abs(pq[n_flat] - pq[0]) <= flat_tol_deg:
        n_flat += 1
    return float(fq[0]), float(fq[n_flat - 1])


def inband_gains(response: Any, q: tuple[float, float]) -> np.ndarray:
    """Mean gain per amplitude over the quasistatic range ``q`` (output/input units)."""
    fr = np.asarray(response.frequencies_hz, dtype=float)
    inband = (fr >= q[0] * (1 - 1e-9)) & (fr <= q[1] * (1 + 1e-9))
    g_rows = np.atleast_2d(np.asarray(response.gain, dtype=float))
    return np.array([float(np.mean(row[inband])) for row in g_rows])


def choose_implementation(band: tuple[float, float], angles: Sequence[float],
                          tol_deg: float) -> tuple[str, int]:
    """Step 3: ``('pd' | 'hilbert' | 'lead', lead order)`` from the band ratio.

    ``f2/f1 <= 1.25`` is one frequency (PD phaser), ``<= 4`` a small band
    (FIR Hilbert), otherwise the phase lead of the smallest order meeting
    ``tol_deg`` (:data:`~phaser_ros.core.phasers.LEAD_TOLERANCE_DEG_PER_DEG`).
    """
    ratio = band[1] / band[0]
    order = _lead_order(angles, band, tol_deg)
    if ratio <= 1.25:
        return "pd", order
    if ratio <= 4.0:
        return "hilbert", order
    return "lead", order


def phaser_responses(implementation: str, mode: str, angles: Sequence[float], angle0: float,
                     band: tuple[float, float], order: int, fs: float, grid: np.ndarray
                     ) -> tuple[list[np.ndarray], np.ndarray]:
    """Responses of the phaser(s) a mode uses on ``grid``: ``(for the margins, nominal)``.

    ``gain_only``: 1; fixed (or PD / Hilbert): the phaser at ``angle0``;
    variable: the leads at the smallest, nominal and largest angle (the
    margins must hold for every angle the schedule can reach).
    """
    from .phasers import HilbertPhaser, LeadPhaser, PDPhaser

    one = np.ones_like(grid, dtype=complex)
    if mode == "gain_only":
        return [one], one
    if mode == "variable":
        used = sorted({float(min(angles)), float(max(angles)), float(angle0)})
        nom = LeadPhaser(angle0, band, order, fs, refine=True).frequency_response(grid)
        return [LeadPhaser(a, band, order, fs, refine=True).frequency_response(grid)
                for a in used], nom
    if implementation == "pd":
        h = PDPhaser(angle0, math.sqrt(band[0] * band[1]), fs).frequency_response(grid)
        return [h], h
    if implementation == "hilbert":
        h = HilbertPhaser(angle0, fs, band_hz=band).frequency_response(grid)
        return [h], h
    nom = LeadPhaser(angle0, band, order, fs, refine=True).frequency_response(grid)
    return [nom], nom


def command_authority(kff: float, a_ref: float, phaser_peak: float,
                      limits: tuple[float, float]) -> float:
    """Largest proportional gain: a full-range reference step on top of the feed-forward.

    ``(u_lim - kff a_ref |Φ|max) / (2 a_ref)``: a step of the reference across
    the nominal output range ``2 a_ref`` must not saturate the proportional
    path on top of the feed-forward (the integrator is protected by anti-windup).
    """
    u_lim = min(abs(limits[0]), abs(limits[1]))
    ff_peak = kff * a_ref * phaser_peak
    k = (u_lim - ff_peak) / (2.0 * a_ref)
    if not k > 0:
        raise ValueError(f"no command headroom: the feed-forward alone needs {ff_peak!r} of the "
                         f"limit {u_lim!r}")
    return k


#: the modes the procedure designs: phaser none / fixed / variable in tandem
#: (on the feedback and the feed-forward), fixed / variable on the
#: feed-forward only, with the static feed-forward or (given a model) the
#: inverse Preisach model
SEARCHED_MODES = ("gain_only", "fixed", "variable", "feedforward_fixed", "feedforward_variable",
                  "inverse_preisach", "inverse_preisach_fixed", "inverse_preisach_variable")


def _identified(response: Any, band: tuple[float, float], a0: float, flat_tol_deg: float,
                angle_tolerance_deg: float | None, variable_threshold_deg: float,
                magnitude_source: str, estimator_dead_band: float | None) -> dict[str, Any]:
    """Steps 2-3 of the design: the quasistatic range and the lags there, the phaser's
    implementation and order, the in-band gains and feed-forward, the variable phaser's
    schedule (in the units of ``magnitude_source``) and the estimator's dead band."""
    from .identification import phase_table

    # step 2: the lags over the quasistatic range
    q1, q2 = quasistatic_range(response, band, a0, flat_tol_deg)
    table = phase_table(response, (q1, q2))
    amps = np.asarray(table.amplitudes, dtype=float)
    lags = np.asarray(table.lag_deg, dtype=float)
    lag0 = float(np.interp(a0, amps, lags))
    spread = float(lags.max() - lags.min()) if lags.size > 1 else 0.0
    recommended_phaser = "variable" if (lags.size > 1 and spread > variable_threshold_deg) \
        else "fixed"
    # step 3: implementation
    if angle_tolerance_deg is None:
        angle_tolerance_deg = max(0.05, 0.01 * float(np.max(np.abs(lags))))
    implementation, order = choose_implementation(band, lags, angle_tolerance_deg)
    g_band = inband_gains(response, (q1, q2))
    g0 = float(np.interp(a0, amps, g_band)) if amps.size > 1 else float(g_band[0])
    if not g0 > 0:
        raise ValueError(f"in-band plant gain at the nominal amplitude must be > 0, got {g0!r}")
    kff = 1.0 / g0
    if magnitude_source == "reference":
        sched = g_band * amps
        if np.any(np.diff(sched) <= 0):
            raise ValueError(
                "the output amplitude g(A)·A is not increasing over the identified amplitudes "
                f"({sched.tolist()!r}); schedule on magnitude_source='input' instead")
    else:
        sched = amps
    dead = (0.01 * float(sched.min()) if estimator_dead_band is None
            else finite("estimator_dead_band", estimator_dead_band))
    return dict(q1=q1, q2=q2, amps=amps, lags=lags, lag0=lag0,
                recommended_phaser=recommended_phaser, implementation=implementation,
                order=order, g_band=g_band, g0=g0, kff=kff, sched=sched, dead=dead)


def _common_notes(idf: dict[str, Any], recommended: str, operating: tuple[float, float],
                  req: Any, n_rows: int, res: Any, switch_safe: bool, margin_hz: float,
                  dyn: Any) -> dict[str, Any]:
    """The design notes every mode's configuration shares (identification, requirements,
    objective)."""
    return {
        "implementation": idf["implementation"],
        "recommended_phaser": idf["recommended_phaser"],
        "recommended_mode": recommended,
        "identified_amplitudes": [float(a) for a in idf["amps"]],
        "identified_lag_deg": [float(v) for v in idf["lags"]],
        "quasistatic_hz": [float(idf["q1"]), float(idf["q2"])],
        "lag_at_nominal_deg": idf["lag0"],
        "inband_gain": idf["g0"],
        "operating_hz": [float(operating[0]), float(operating[1])],
        "requirements": (f"GM >= {req.gain_margin_db:g} dB, PM >= {req.phase_margin_deg:g} deg, "
                         f"Ms <= {req.sensitivity_peak_max:g} on every one of {n_rows} "
                         "identified rows" + (" and on them with the resonance moved -10 % and "
                                              "+10 %" if res is not None else "")
                         + f", loop delay 1/rate + {req.extra_delay_s * 1e3:g} ms; "
                         f"chatter <= {req.chatter_ratio_max:g}"
                         + ("; with every phaser (none, fixed, variable): safe to switch live"
                            if switch_safe else "; with the mode's own phaser")),
        "identified_resonance": ("none" if res is None else
                                 f"{res[0]:.4g} Hz, damping {res[1]:.3g}"),
        "margin_data_up_to_hz": margin_hz,
        "objective": ("M + 0.5 max|r-y| (eq. 22, simulated on the identified model: Preisach "
                      f"fit + {dyn[0]} dynamics)" if dyn else
                      "min |1 + L| over the operating range (no model: frequency domain)"),
    }


def design_controller(
    response: Any,
    preset: Any = None,
    *,
    loop_responses: Sequence[Any] = (),
    rate_hz: float | None = None,
    band_hz: tuple[float, float] | None = None,
    operating_hz: tuple[float, float] | None = None,
    nominal_amplitude: float | None = None,
    command_limits: tuple[float, float] | None = None,
    requirements: Any = None,
    extra_delay_s: float | None = None,
    angle_tolerance_deg: float | None = None,
    variable_threshold_deg: float = 1.0,
    magnitude_estimator: str = "loop",
    magnitude_source: str = "reference",
    estimator_dead_band: float | None = None,
    flat_tol_deg: float = 1.0,
    mode: str | None = None,
    modes: Sequence[str] | None = None,
    model: Any = None,
    model_file: str = "",
    evaluation_hz: Sequence[float] | None = None,
    output_range: tuple[float, float] | None = None,
    n_simulated: int = 4,
    n_grid: int = 500,
    log: Any = None,
    all_modes: bool = False,
    switch_safe: bool = False,
    elements: Sequence[str] = ("rolloff", "notch", "lag"),
) -> Any:
    """The one design procedure: the paper's Sec. VIII-C steps, then the loop search.

    Parameters
    ----------
    response : FrequencyResponse
        Open-loop first-harmonic response for several input amplitudes
        (step 1), covering at least the operational band.
    preset : PresetInfo or mapping, optional
        Supplies defaults: ``fs_hz``, ``band_hz``, ``nominal_amplitude``,
        ``command_limit``, ``test_frequencies_hz``.
    loop_responses : sequence of FrequencyResponse
        Margin runs (to Nyquist, up to the command limit); with ``response``
        they give the rows on which every requirement must hold
        (:func:`~phaser_ros.core.loop_design.margin_rows`).
    rate_hz, band_hz, operating_hz, nominal_amplitude, command_limits
        Controller rate (Hz), operational band of the phaser (Hz), frequencies
        the loop must serve (Hz; default the preset's test frequencies, else
        the band), design amplitude (input units), driver limits (input units).
    requirements : Requirements, optional
        Margins and chatter bound (default GM 6 dB, PM 45 deg, Ms 2,
        chatter 0.02; :class:`~phaser_ros.core.loop_design.Requirements`).
    extra_delay_s : float, optional
        Loop delay beyond one period (s); overrides ``requirements``'.
    angle_tolerance_deg : float, optional
        Phase accuracy of the lead over the band (deg); default
        ``max(0.05, 0.01 · max angle)``.  Selects the order.
    variable_threshold_deg : float
        The lag spread over the amplitudes (deg) above which the variable
        phaser is the recommended phaser.
    magnitude_estimator, magnitude_source, estimator_dead_band
        Variable phaser scheduling (see :class:`ControllerConfig`); the dead
        band defaults to 1 % of the smallest table amplitude.
    flat_tol_deg : float
        Flatness tolerance of the quasistatic range (deg).
    mode : str, optional
        The mode whose design is returned; default the recommended one (the
        lowest objective among those searched).
    modes : sequence of str, optional
        Modes to design (default :data:`SEARCHED_MODES`, the inverse ones only
        with a ``model``; ``mode`` is always included).
    model : PreisachModel, optional
        The identified Preisach model: the objective is simulated on it (with
        the fitted dynamics, :func:`~phaser_ros.core.loop_design.identified_plant`)
        and the inverse modes use it.  Without one the loops are chosen in the
        frequency domain (best ``min |1 + L|``) and no inverse mode is designed.
    model_file : str
        Written into the inverse modes' configurations (``model_file``).
    evaluation_hz : sequence of float, optional
        Frequencies of the objective's grid (default the ends of ``operating_hz``).
    output_range : (float, float), optional
        Output range at the largest identified amplitude (output units) for the
        objective's references; default simulated on the model.
    n_simulated : int
        Best-ranked shapes per mode simulated for the objective.
    n_grid : int
        Log-spaced frequency points for the loop analysis.
    log : callable, optional
        Receives one line per simulated candidate.
    all_modes : bool
        Return ``{mode: ControllerConfig}`` for every designed mode instead.
    elements : sequence of str
        The optional structure elements searched beside the PI
        (:data:`~phaser_ros.core.loop_design.ELEMENTS`).
    switch_safe : bool
        Require the margins of every mode's loop with *every* phaser the
        controller node can switch to live (none, fixed, variable) -- the
        loop then stays within the requirements whatever ``mode`` a user sets
        (a loop tuned with a 38 deg lead can be unstable without it).  False:
        each mode at its own best, margins for its own phaser only (how
        ``compare`` sets the structures against each other).

    Returns
    -------
    ControllerConfig or dict
        ``notes`` hold the identified lags, the chosen structure and why, the
        worst margins over every row, the objective (when simulated) and the
        other modes' figures.

    Notes
    -----
    Steps 2-3 (:func:`quasistatic_range`, :func:`choose_implementation`): the
    lags are minus the mean phase per amplitude over the quasistatic range;
    fixed angle the lag at the nominal amplitude, variable table all lags.
    The feed-forward is ``kff = 1/g(A0)``, the quasistatic gain at the
    nominal amplitude.  Step 4 is :mod:`phaser_ros.core.loop_design`.
    """
    from . import loop_design as ld

    req = _requirements(requirements, extra_delay_s)
    fs, band, (f_lo, f_hi), (c_lo, c_hi), a0 = _design_inputs(
        response, preset, rate_hz, band_hz, operating_hz, command_limits, nominal_amplitude)
    f1, f2 = band

    # steps 2-3: lags, implementation, feed-forward, schedule
    idf = _identified(response, band, a0, flat_tol_deg, angle_tolerance_deg,
                      variable_threshold_deg, magnitude_source, estimator_dead_band)
    modes = _modes_to_design(modes, mode, model, idf["lags"], idf["implementation"])

    # step 4: the loop -- rows, delay, structures, gains
    grid = np.geomspace(min(f1, f_lo) / 3.0, 0.499 * fs, int(n_grid))
    pl = _plant_loops(response, loop_responses, grid, fs, req, a0)
    op = (grid >= f_lo * (1 - 1e-9)) & (grid <= f_hi * (1 + 1e-9))
    if not np.any(op):
        op = np.arange(grid.size) == int(np.argmin(np.abs(grid - math.sqrt(f_lo * f_hi))))
    shapes = ld.shapes_for(f_hi, f2, fs, pl["res"], elements=elements)
    ranked, k_auths = _rank_loops(modes, idf, shapes, pl, band, fs, grid, op, req, a0,
                                  (c_lo, c_hi), switch_safe)
    build = _config_builder(idf, band, fs, (c_lo, c_hi), magnitude_estimator,
                            magnitude_source, model_file)
    f_top = max(float(np.max(r.frequencies_hz)) for r in [response, *loop_responses])
    evaluate, dyn = None, None
    if model is not None:
        evaluate, dyn = _objective_evaluator(model, idf, pl["rows"][pl["i_nom"]], grid, f_top,
                                             fs, (c_lo, c_hi), output_range, evaluation_hz,
                                             (f_lo, f_hi), a0)
    best = ld.search_loops({m_: (lambda ch, m_=m_: build(m_, ch)) for m_ in modes}, ranked,
                           evaluate, req, n_simulated=n_simulated, log=log)

    def objective_of(m_):
        return best[m_].objective.get("objective", -best[m_].score)

    recommended = min(modes, key=objective_of)
    common = _common_notes(idf, recommended, (f_lo, f_hi), req, len(pl["rows"]), pl["res"],
                           switch_safe, f_top, dyn)
    out = _designs_with_notes(modes, best, build, k_auths, common)
    if all_modes:
        return out
    return out[mode if mode else recommended]


def _requirements(requirements: Any, extra_delay_s: float | None) -> Any:
    """The design requirements (default :class:`~.loop_design.Requirements`), with
    ``extra_delay_s`` (s) in place of theirs when given."""
    from . import loop_design as ld

    req = requirements if requirements is not None else ld.Requirements()
    if extra_delay_s is not None:
        req = ld.Requirements(req.gain_margin_db, req.phase_margin_deg, req.sensitivity_peak_max,
                              float(extra_delay_s), req.chatter_ratio_max)
    return req


def _design_inputs(response: Any, preset: Any, rate_hz: float | None,
                   band_hz: tuple[float, float] | None, operating_hz: tuple[float, float] | None,
                   command_limits: tuple[float, float] | None,
                   nominal_amplitude: float | None) -> tuple:
    """The design's validated inputs, the preset filling what is not given.

    Returns ``(fs, (f1, f2), (f_lo, f_hi), (c_lo, c_hi), a0)``: rate (Hz), the
    phaser band (Hz), the operating range (Hz), the driver limits and the
    nominal amplitude (input units). Raises ``ValueError`` naming a missing or
    bad value.
    """
    fs = rate_hz if rate_hz is not None else _get(preset, "fs_hz",
                                                  getattr(response, "fs_hz", None))
    fs = finite("rate_hz", fs)
    band = band_hz if band_hz is not None else _get(preset, "band_hz")
    if band is None:
        raise ValueError("band_hz is required (no preset given)")
    f1, f2 = (finite("band_hz", b) for b in band)
    if not 0 < f1 < f2 < fs / 2:
        raise ValueError(f"band_hz must satisfy 0 < f1 < f2 < rate_hz/2, got {band!r}")
    if operating_hz is None:
        tf = _get(preset, "test_frequencies_hz")
        operating_hz = (min(tf), max(tf)) if tf else (f1, f2)
    f_lo, f_hi = (finite("operating_hz", v) for v in operating_hz)
    if not 0 < f_lo <= f_hi < fs / 2:
        raise ValueError(
            f"operating_hz must satisfy 0 < lo <= hi < rate_hz/2, got {operating_hz!r}")
    if command_limits is None:
        lim = _get(preset, "command_limit")
        if lim is None:
            raise ValueError("command_limits is required (no preset given)")
        command_limits = (-float(lim), float(lim))
    c_lo, c_hi = (finite("command_limits", v) for v in command_limits)
    amps_all = np.asarray(response.amplitudes, dtype=float)
    a0 = nominal_amplitude if nominal_amplitude is not None else _get(
        preset, "nominal_amplitude", float(np.median(amps_all)))
    a0 = finite("nominal_amplitude", a0)
    return fs, (f1, f2), (f_lo, f_hi), (c_lo, c_hi), a0


def _modes_to_design(modes: Sequence[str] | None, mode: str | None, model: Any,
                     lags: np.ndarray, implementation: str) -> list[str]:
    """The modes to design: ``modes`` (default :data:`SEARCHED_MODES` that the data allow:
    the variable phaser only with an amplitude-dependent lag and a lead, the inverse modes
    only with a model) plus ``mode``; ``ValueError`` for a mode the data cannot serve."""
    if modes is None:  # variable only with an amplitude-dependent lag and a lead
        modes = [m for m in SEARCHED_MODES if (model is not None or m not in INVERSE_MODES)
                 and (phaser_mode(m) != "variable" or (lags.size > 1 and
                                                       implementation == "lead"))]
    modes = list(dict.fromkeys(list(modes) + ([mode] if mode else [])))
    for m_ in modes:
        if m_ not in CONFIG_MODES:
            raise ValueError(f"mode must be one of {CONFIG_MODES}, got {m_!r}")
        if m_ in INVERSE_MODES and model is None:
            raise ValueError(f"mode {m_!r} needs the identified Preisach model (model=...)")
        if phaser_mode(m_) == "variable" and lags.size < 2:
            raise ValueError("mode 'variable' needs a response with at least two amplitudes")
    return modes


def _plant_loops(response: Any, loop_responses: Sequence[Any], grid: np.ndarray, fs: float,
                 req: Any, a0: float) -> dict[str, Any]:
    """The plant rows every requirement must hold on, with the loop delay.

    Returns a dict: ``rows`` and ``row_amps`` (:func:`~.loop_design.margin_rows`),
    ``plant_loops`` (each row times the delay, then the rows with the resonance
    moved -10 % and +10 % if the margin runs show one), ``i_nom`` (the row
    nearest ``a0``), ``nominal`` (its loop) and ``res`` (the resonance, or None).
    """
    from . import loop_design as ld

    rows, row_amps = ld.margin_rows([response, *loop_responses], grid)
    delay = ld.loop_delay(grid, fs, req.extra_delay_s)
    plant_loops = [row * delay for row in rows]
    i_nom = int(np.argmin([abs(math.log(a / a0)) if a > 0 else math.inf for a in row_amps]))
    order_rows = sorted(range(len(rows)), key=lambda i: (
        -float(np.max(np.abs(rows[i]))), abs(math.log(max(row_amps[i], 1e-12) / a0))))
    res = ld.resonance([rows[order_rows[0]]], grid) if loop_responses else None
    nominal = plant_loops[i_nom]
    if res is not None:  # the margins must survive a +-10 % drift of the resonance
        plant_loops = plant_loops + [r * delay for r in ld.drifted_rows(rows, grid,
                                                                         0.3 * res[0])]
    return dict(rows=rows, row_amps=row_amps, plant_loops=plant_loops, i_nom=i_nom,
                nominal=nominal, res=res)


def _rank_loops(modes: Sequence[str], idf: dict[str, Any], shapes: Sequence[Any],
                pl: dict[str, Any], band: tuple[float, float], fs: float, grid: np.ndarray,
                op: np.ndarray, req: Any, a0: float, limits: tuple[float, float],
                switch_safe: bool) -> tuple[dict[str, list], dict[str, float]]:
    """Per mode, the loop shapes with their stable gains, ranked on the nominal row.

    One margin search per phaser inside the loop, shared by its modes (with
    ``switch_safe`` one for every phaser the node can switch to live). Returns
    ``(ranked, k_auths)``: the ranked candidates and the command-authority gain
    per mode; ``ValueError`` if a mode has no loop meeting the margins.
    """
    from . import loop_design as ld

    implementation, order = idf["implementation"], idf["order"]
    lags, lag0, kff, g0 = idf["lags"], idf["lag0"], idf["kff"], idf["g0"]
    a_ref = g0 * a0
    ranked: dict[str, list] = {}
    k_auths: dict[str, float] = {}
    stable: dict[str, Any] = {}  # one margin search per phaser, shared by its modes
    union: list = []
    if switch_safe:  # every phaser the node can switch to live, for every mode
        for pm_ in ("gain_only", "fixed") + (("variable",) if lags.size > 1 else ()):
            union += phaser_responses(implementation, pm_, lags, lag0, band, order, fs, grid)[0]
    for m_ in modes:
        pm_ = loop_phaser_mode(m_)  # the phaser inside the loop: margins and score
        phs, ph_nom = phaser_responses(implementation, pm_, lags, lag0, band, order, fs, grid)
        ff_nom = ph_nom  # the phaser the feed-forward passes: authority
        if m_ in FEEDFORWARD_MODES:
            ff_nom = phaser_responses(implementation, phaser_mode(m_), lags, lag0, band, order,
                                      fs, grid)[1]
        key = "switch-safe" if switch_safe else pm_
        if key not in stable:
            stable[key] = ld.stable_gains(shapes, pl["plant_loops"],
                                          union if switch_safe else phs, grid, fs, req)
        pm_ = key
        ff = kff if m_ not in INVERSE_MODES else 0.0
        k_auths[m_] = command_authority(ff, a_ref, float(np.max(np.abs(ff_nom[op]))), limits)
        ranked[m_] = ld.rank_shapes(shapes, stable[pm_], pl["nominal"] * ph_nom, grid, op, fs,
                                    k_auths[m_])
        if not ranked[m_]:
            raise ValueError(f"no loop meets the stability margins on the measured plant for "
                             f"mode {m_!r}")
    return ranked, k_auths


def _config_builder(idf: dict[str, Any], band: tuple[float, float], fs: float,
                    limits: tuple[float, float], magnitude_estimator: str,
                    magnitude_source: str, model_file: str):
    """``build(mode, choice) -> ControllerConfig``: a searched loop choice as a configuration
    (the identified phaser and schedule, the choice's gain and structure)."""
    f1, f2 = band
    c_lo, c_hi = limits
    implementation = idf["implementation"]
    base = dict(rate_hz=fs, feedforward_gain=idf["kff"], band_hz=band, order=idf["order"],
                refine=True, angle_deg=float(idf["lag0"]),
                table_amplitudes=tuple(float(a) for a in idf["sched"]),
                table_angles_deg=tuple(float(a) for a in idf["lags"]),
                magnitude_estimator=magnitude_estimator, magnitude_source=magnitude_source,
                estimator_dead_band=idf["dead"], interpolation="pchip", command_min=c_lo,
                command_max=c_hi, rolloff_order=2, anti_windup=True,
                pd_frequency_hz=math.sqrt(f1 * f2), hilbert_numtaps=0, integral_leak_hz=0.0)

    def phaser_of(m_: str) -> str:
        pm = phaser_mode(m_)
        if pm == "fixed" and implementation != "lead":
            return implementation
        return pm

    def build(m_: str, ch: Any) -> ControllerConfig:
        sh = ch.shape
        nt = sh.notch
        keep = m_ in INVERSE_MODES or m_ in FEEDFORWARD_MODES
        return ControllerConfig(mode=m_ if keep else phaser_of(m_),
                                loop_gain=float(ch.loop_gain), integral_hz=float(sh.integral_hz),
                                rolloff_hz=float(sh.rolloff_hz),
                                notch_hz=float(nt[0]) if nt else 0.0,
                                notch_zero_damping=float(nt[1]) if nt else 0.05,
                                notch_pole_damping=float(nt[2]) if nt else 0.7,
                                lag_hz=float(sh.lag[0]) if sh.lag else 0.0,
                                lag_ratio=float(sh.lag[1]) if sh.lag else 10.0,
                                model_file=model_file if m_ in INVERSE_MODES else "",
                                **base)
    return build


def _objective_evaluator(model: Any, idf: dict[str, Any], nominal_row: np.ndarray,
                         grid: np.ndarray, f_top: float, fs: float,
                         limits: tuple[float, float], output_range: Any, evaluation_hz: Any,
                         operating: tuple[float, float], a0: float):
    """``(evaluate, dyn)``: the closed-loop objective of a configuration, simulated on the
    identified plant (the model with the dynamics fitted to ``nominal_row`` up to
    ``f_top`` Hz), over the operating cells; ``dyn`` the fitted dynamics."""
    from . import loop_design as ld

    amps, q1, g_band = idf["amps"], idf["q1"], idf["g_band"]
    f_lo, f_hi = operating
    a_ref = idf["g0"] * a0
    dyn = ld.fit_dynamics(nominal_row, grid, f_top)
    plant = ld.identified_plant(model, dyn, fs, limits)
    if output_range is None:
        from .signals import sine

        _, u = sine(float(amps[-1]), q1, 2.0 / q1, fs)
        plant.reset()
        y = plant.simulate(u)[int(fs / q1):]
        output_range = (float(y.min()), float(y.max()))
    ev_hz = list(evaluation_hz) if evaluation_hz else sorted({f_lo, f_hi})
    pick = sorted({0, int(np.argmin(np.abs(amps - a0))), amps.size - 1})
    cells, centre = ld.operating_cells(amps[pick], g_band[pick], ev_hz, output_range, 3)
    nom_cell = min(cells, key=lambda c: (abs(c["reference_amplitude"] - a_ref),
                                         -c["frequency_hz"]))
    chatter_cell = dict(nom_cell, periods=6)

    def evaluate(cfg: ControllerConfig) -> dict:
        return ld.closed_loop_objective(lambda: make_controller(cfg, model=model), plant,
                                        cells, centre, fs, chatter_cell)
    return evaluate, dyn


def _designs_with_notes(modes: Sequence[str], best: dict[str, Any], build, k_auths: dict,
                        common: dict[str, Any]) -> dict[str, ControllerConfig]:
    """Each mode's configuration with its notes: the common ones, every mode's objective
    figures, and its own structure, margins (GM dB, PM deg, crossover Hz, Ms) and objective."""
    for m_ in modes:
        ob = best[m_].objective
        if ob:
            common[f"design_{m_}"] = (f"M {ob['M']:.5g}, max|r-y| {ob['max_error']:.4g}, "
                                      f"chatter {ob['chatter_ratio']:.3g}; "
                                      f"{best[m_].shape.label()}, K {best[m_].loop_gain:.4g}")
    out = {}
    for m_ in modes:
        ch = best[m_]
        mg = ch.margins
        cfg = build(m_, ch)
        notes = dict(common)
        notes.update({
            "structure": ch.shape.label(),
            "loop_gain_limited_by": ch.limit,
            "command_authority_gain": k_auths[m_],
            "gain_margin_db": 20 * math.log10(mg["gain_margin"]) if math.isfinite(
                mg["gain_margin"]) else math.inf,
            "phase_margin_deg": mg["phase_margin_deg"],
            "crossover_hz": mg["crossover_hz"],
            "sensitivity_peak": mg["sensitivity_peak"],
            "min_return_difference_in_operating_range": ch.score,
        })
        if ch.objective:
            notes.update({"objective_M": ch.objective["M"],
                          "objective_max_error": ch.objective["max_error"],
                          "objective_chatter_ratio": ch.objective["chatter_ratio"]})
        out[m_] = cfg.replace(notes=notes)
    return out
