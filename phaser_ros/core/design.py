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

ROS parameters (the controller node reads exactly these keys)
-------------------------------------------------------------
Every value is typed as listed (a ``double`` never receives an integer in
the YAML: ``1.0``, not ``1``); no list is empty.

=======================  =========  ==========================================
name                     type       meaning (units)
=======================  =========  ==========================================
``rate_hz``              double     controller rate (Hz); the phaser is
                                    discretized for it
``mode``                 string     ``variable`` | ``fixed`` | ``hilbert`` |
                                    ``pd`` | ``gain_only``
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
                                    0 = pure integrator (PI)
=======================  =========  ==========================================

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
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from .control import MAGNITUDE_SOURCES, MODES, PhaserController

__all__ = [
    "ControllerConfig",
    "ROS_PARAMETERS",
    "make_phaser",
    "make_controller",
    "design_controller",
    "loop_margins",
    "plant_rows",
]

#: parameter name -> (python type, units, one-line description); the ROS
#: controller node declares exactly these.
ROS_PARAMETERS: dict[str, tuple[type, str, str]] = {
    "rate_hz": (float, "Hz", "controller rate"),
    "mode": (str, "", "variable | fixed | hilbert | pd | gain_only"),
    "loop_gain": (float, "command/output", "proportional loop gain K"),
    "integral_hz": (float, "Hz", "PI corner frequency (0: no integral action)"),
    "feedforward_gain": (float, "command/output", "feed-forward gain kff"),
    "band_hz": (list, "Hz", "operational band [f1, f2] of the phaser"),
    "order": (int, "", "lead order (zero/pole pairs)"),
    "refine": (bool, "", "least-squares refinement of the lead roots"),
    "angle_deg": (float, "deg", "fixed phaser angle, positive = lead"),
    "table_amplitudes": (list, "input units", "variable phaser: plant-input peak amplitudes"),
    "table_angles_deg": (list, "deg", "variable phaser: angle at each amplitude"),
    "magnitude_estimator": (str, "", "loop | instantaneous"),
    "magnitude_source": (str, "", "input | command | reference"),
    "estimator_dead_band": (float, "input units", "reversal dead band of the loop estimator"),
    "interpolation": (str, "", "pchip | linear"),
    "command_min": (float, "input units", "actuator driver's lower limit"),
    "command_max": (float, "input units", "actuator driver's upper limit"),
    "rolloff_hz": (float, "Hz", "roll-off on the feedback correction (0: none)"),
    "rolloff_order": (int, "", "roll-off order, 1 or 2"),
    "anti_windup": (bool, "", "conditional integration while saturated"),
    "pd_frequency_hz": (float, "Hz", "design frequency of the PD phaser"),
    "hilbert_numtaps": (int, "", "FIR length of the Hilbert phaser (odd; 0: from band_hz)"),
    "integral_leak_hz": (float, "Hz", "leak of the integrator (0: pure integrator)"),
}

ESTIMATORS = ("loop", "instantaneous")
INTERPOLATIONS = ("pchip", "linear")


def _fin(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


@dataclass
class ControllerConfig:
    """A complete controller configuration (what the controller node runs).

    Attributes are the ROS parameters of the module docstring, with the same
    names and units.  ``rolloff_hz = 0`` means no roll-off.  ``notes`` holds
    the design's bookkeeping (margins, limiting factor, identified lags); it
    is written into the YAML as comments only, never as parameters.
    """

    rate_hz: float
    mode: str = "variable"
    loop_gain: float = 0.0
    integral_hz: float = 0.0
    feedforward_gain: float = 0.0
    band_hz: tuple[float, float] = (0.1, 10.0)
    order: int = 4
    refine: bool = True
    angle_deg: float = 0.0
    table_amplitudes: tuple[float, ...] = (1.0,)
    table_angles_deg: tuple[float, ...] = (0.0,)
    magnitude_estimator: str = "loop"
    magnitude_source: str = "reference"
    estimator_dead_band: float = 0.0
    interpolation: str = "pchip"
    command_min: float = -1.0
    command_max: float = 1.0
    rolloff_hz: float = 0.0
    rolloff_order: int = 2
    anti_windup: bool = True
    pd_frequency_hz: float = 1.0
    hilbert_numtaps: int = 0
    integral_leak_hz: float = 0.0
    notes: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------ validation
    def validate(self) -> None:
        """Check every field; raise ``ValueError`` naming the offending value."""
        self.rate_hz = _fin("rate_hz", self.rate_hz)
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("loop_gain", "integral_hz", "feedforward_gain", "angle_deg",
                     "estimator_dead_band", "command_min", "command_max", "rolloff_hz",
                     "pd_frequency_hz"):
            setattr(self, name, _fin(name, getattr(self, name)))
        if self.loop_gain < 0:
            raise ValueError(f"loop_gain must be >= 0, got {self.loop_gain!r}")
        nyq = self.rate_hz / 2.0
        if not 0.0 <= self.integral_hz < nyq:
            raise ValueError(f"integral_hz must lie in [0, rate_hz/2), got {self.integral_hz!r}")
        try:
            f1, f2 = (float(v) for v in self.band_hz)
        except (TypeError, ValueError):
            raise ValueError(f"band_hz must be [f1, f2] in Hz, got {self.band_hz!r}") from None
        if not (math.isfinite(f1) and math.isfinite(f2) and 0.0 < f1 < f2):
            raise ValueError(f"band_hz must satisfy 0 < f1 < f2, got {self.band_hz!r}")
        if f2 >= nyq:
            raise ValueError(f"band_hz upper edge {f2!r} Hz must be below rate_hz/2 = {nyq!r} Hz")
        self.band_hz = (f1, f2)
        if isinstance(self.order, bool) or int(self.order) != self.order or self.order < 1:
            raise ValueError(f"order must be an integer >= 1, got {self.order!r}")
        self.order = int(self.order)
        if abs(self.angle_deg) >= 90.0:
            raise ValueError(f"angle_deg must satisfy |angle_deg| < 90, got {self.angle_deg!r}")
        amps = tuple(_fin("table_amplitudes", a) for a in self.table_amplitudes)
        angs = tuple(_fin("table_angles_deg", a) for a in self.table_angles_deg)
        if not amps or len(amps) != len(angs):
            raise ValueError(
                f"table_amplitudes ({len(amps)}) and table_angles_deg ({len(angs)}) must be "
                "non-empty and of equal length")
        if any(b <= a for a, b in zip(amps, amps[1:])) or amps[0] < 0:
            raise ValueError(f"table_amplitudes must be >= 0 and strictly increasing, got {amps!r}")
        if any(abs(a) >= 90.0 for a in angs):
            raise ValueError(f"table_angles_deg must satisfy |angle| < 90, got {angs!r}")
        if self.mode == "variable" and len(amps) < 2:
            raise ValueError("mode 'variable' needs at least two table entries, got "
                             f"{len(amps)}")
        self.table_amplitudes, self.table_angles_deg = amps, angs
        if self.magnitude_estimator not in ESTIMATORS:
            raise ValueError(f"magnitude_estimator must be one of {ESTIMATORS}, "
                             f"got {self.magnitude_estimator!r}")
        if self.magnitude_source not in MAGNITUDE_SOURCES:
            raise ValueError(f"magnitude_source must be one of {MAGNITUDE_SOURCES}, "
                             f"got {self.magnitude_source!r}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, "
                             f"got {self.interpolation!r}")
        if self.estimator_dead_band < 0:
            raise ValueError(f"estimator_dead_band must be >= 0, got {self.estimator_dead_band!r}")
        if not self.command_min < self.command_max:
            raise ValueError(f"command_min {self.command_min!r} must be < command_max "
                             f"{self.command_max!r}")
        if self.rolloff_hz < 0 or self.rolloff_hz >= nyq:
            raise ValueError(f"rolloff_hz must lie in [0, rate_hz/2) (0 = none), "
                             f"got {self.rolloff_hz!r}")
        if self.rolloff_order not in (1, 2):
            raise ValueError(f"rolloff_order must be 1 or 2, got {self.rolloff_order!r}")
        if not 0.0 < self.pd_frequency_hz < nyq:
            raise ValueError(f"pd_frequency_hz must lie in (0, rate_hz/2), "
                             f"got {self.pd_frequency_hz!r}")
        n = self.hilbert_numtaps
        if isinstance(n, bool) or int(n) != n or (n != 0 and (n < 3 or int(n) % 2 == 0)):
            raise ValueError(f"hilbert_numtaps must be 0 (auto) or an odd integer >= 3, got {n!r}")
        self.integral_leak_hz = _fin("integral_leak_hz", self.integral_leak_hz)
        if not 0.0 <= self.integral_leak_hz < nyq:
            raise ValueError(f"integral_leak_hz must lie in [0, rate_hz/2), "
                             f"got {self.integral_leak_hz!r}")
        self.hilbert_numtaps = int(n)
        self.refine = bool(self.refine)
        self.anti_windup = bool(self.anti_windup)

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
        params: dict[str, Any] = {}
        for name, (typ, _units, _text) in ROS_PARAMETERS.items():
            value = getattr(self, name)
            if typ is float:
                value = float(value)
            elif typ is int:
                value = int(value)
            elif typ is bool:
                value = bool(value)
            elif typ is list:
                value = [float(v) for v in value]
            else:
                value = str(value)
            params[name] = value
        return {node_name: {"ros__parameters": params}}

    @classmethod
    def from_ros_params(cls, params: Mapping[str, Any]) -> "ControllerConfig":
        """Build a config from a parameter mapping.

        Accepts the flat ``{name: value}`` dictionary or the nested
        ``{node: {'ros__parameters': {...}}}`` form of :meth:`to_ros_params`.
        Unknown keys raise ``ValueError``; missing keys take the defaults.
        """
        if len(params) == 1:
            (only,) = params.values()
            if isinstance(only, Mapping) and "ros__parameters" in only:
                params = only["ros__parameters"]
        unknown = sorted(set(params) - set(ROS_PARAMETERS))
        if unknown:
            raise ValueError(f"unknown controller parameter(s): {unknown}")
        kwargs = {}
        for name, value in params.items():
            if ROS_PARAMETERS[name][0] is list:
                value = tuple(float(v) for v in value)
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
        Override ``config.mode``.
    """
    from .phasers import HilbertPhaser, LeadPhaser, PDPhaser
    from .variable_phaser import VariablePhaser

    mode = config.mode if mode is None else mode
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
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


def make_controller(config: ControllerConfig, mode: str | None = None, **overrides: Any
                    ) -> PhaserController:
    """Build the :class:`~phaser_ros.core.control.PhaserController` of a configuration.

    Parameters
    ----------
    config : ControllerConfig
    mode : str, optional
        Override ``config.mode`` (e.g. ``'gain_only'`` for the comparator: the
        same loop without the phaser).
    **overrides
        Other fields to change first (``magnitude_estimator='instantaneous'``,
        ``angle_deg=...``); validated like the config itself.
    """
    if mode is not None:
        overrides["mode"] = mode
    if overrides:
        config = config.replace(**overrides)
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


def _worst(margins: Sequence[dict[str, float]]) -> dict[str, float]:
    """Element-wise worst of several margin dictionaries."""
    out = dict(margins[0])
    for m in margins[1:]:
        out["gain_margin"] = min(out["gain_margin"], m["gain_margin"])
        out["phase_margin_deg"] = min(out["phase_margin_deg"], m["phase_margin_deg"])
        out["sensitivity_peak"] = max(out["sensitivity_peak"], m["sensitivity_peak"])
        if math.isnan(out["crossover_hz"]) or (not math.isnan(m["crossover_hz"])
                                               and m["crossover_hz"] > out["crossover_hz"]):
            out["crossover_hz"] = m["crossover_hz"]
    return out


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
    phase_margin_deg: float = 35.0,
    gain_margin_db: float = 4.0,
    sensitivity_peak_max: float = math.inf,
    max_controller_phase_deg: float = 20.0,
    angle_tolerance_deg: float | None = None,
    variable_threshold_deg: float = 1.0,
    compensate_delay: bool = False,
    magnitude_estimator: str = "loop",
    magnitude_source: str = "reference",
    rotation_fraction: float = 1.0 / 3.0,
    estimator_dead_band: float | None = None,
    flat_tol_deg: float = 1.0,
    mode: str | None = None,
    n_grid: int = 600,
) -> ControllerConfig:
    """Run the paper's design procedure (Sec. VIII-C) on identified Bode data.

    Parameters
    ----------
    response : FrequencyResponse
        Open-loop first-harmonic response for several input amplitudes
        (step 1), covering at least the operational band.
    preset : PresetInfo or mapping, optional
        Supplies defaults: ``fs_hz``, ``band_hz``, ``nominal_amplitude``,
        ``command_limit``, ``test_frequencies_hz``.
    loop_responses : sequence of FrequencyResponse
        Extra measurements for the stability margins (typically up to
        Nyquist and up to the command limit in amplitude); the margins must
        hold for every amplitude row of these (:func:`plant_rows`).
    rate_hz : float, optional
        Controller rate (Hz); default ``preset.fs_hz`` then ``response.fs_hz``.
    band_hz : (float, float), optional
        Operational band (step 3); default ``preset.band_hz``.
    operating_hz : (float, float), optional
        Frequencies the loop must serve (the tests); default the range of
        ``preset.test_frequencies_hz``, else ``band_hz``.
    nominal_amplitude : float, optional
        Design amplitude (input units); default ``preset.nominal_amplitude``,
        else the middle of the table.
    command_limits : (float, float), optional
        Driver limits; default ``±preset.command_limit``.
    phase_margin_deg, gain_margin_db, sensitivity_peak_max : float
        Step 4's stability requirements (deg, dB, factor).  Describing-
        function reasoning: a limit cycle of amplitude ``A`` needs
        ``L_A(f) = -1``; the gain margin is therefore required of *every*
        identified amplitude row up to the command limit (:func:`plant_rows`)
        -- a plant with a dead band or saturation has its largest
        high-frequency gain at a large amplitude, where a limit cycle would
        live -- while the phase margin and sensitivity peak (damping) are
        required at the design amplitude.  Defaults 35 deg, 4 dB; the
        sensitivity peak is reported, not bounded, by default.
    max_controller_phase_deg : float
        Upper bound (deg) on the phase the controller's own PI part and
        roll-off may add at the operating frequencies; the bound actually used
        is the smaller of this and the rotation bound below.
    rotation_fraction : float
        The controller's in-band phase ``ψ`` turns the feed-forward's in-phase
        error ``ε = kff·g(A) - 1`` (the plant gain depends on the amplitude)
        into a loop lag of about ``ε sin ψ``, which the (r, y) loop shows like
        hysteresis and no phaser can remove.  ``ψ`` is bounded so that this
        stays below ``rotation_fraction`` times the smallest identified lag:
        ``sin ψ <= rotation_fraction · φ_min / ε_max``.
    angle_tolerance_deg : float, optional
        Required phase accuracy of the lead over the band (deg); default
        ``max(0.05, 0.01 · max angle)``.  Selects the order.
    variable_threshold_deg : float
        A variable phaser is chosen when the lags over the amplitudes differ
        by more than this (deg).
    compensate_delay : bool
        Add the loop's one-sample delay at the operating centre,
        ``360 · fc / rate_hz`` deg, to every angle (default False: the delay
        is the loop's, frequency dependent, and left to the feedback).
    magnitude_estimator, magnitude_source : str
        Variable phaser scheduling (see :class:`ControllerConfig`).  With
        ``magnitude_source='reference'`` (default) the table is indexed by
        the output amplitude ``g(A_j)·A_j`` each identified input amplitude
        produces, so the set point's own amplitude selects the angle.
    estimator_dead_band : float, optional
        Reversal dead band of the loop estimator (input units); default 2 %
        of the smallest table amplitude.
    flat_tol_deg : float
        Flatness tolerance of the quasistatic range (deg).
    mode : {'fixed', 'variable'}, optional
        Force the fixed or variable phaser instead of letting the lag spread
        decide (the margins are then checked for the angles that mode uses).
    n_grid : int
        Log-spaced frequency points for the loop analysis.

    Returns
    -------
    ControllerConfig
        With ``notes`` recording the identified lags, margins, the loop gain
        in the operating range and what limited the gain.

    Notes
    -----
    Step 2, the lag(s): minus the mean phase, per amplitude, over the
    quasistatic range -- the measured frequencies inside the band where the
    nominal-amplitude phase stays within ``flat_tol_deg`` of its value at the
    lowest measured frequency (the run starting there).  Step 3, the implementation: the
    band ratio ``f2/f1`` <= 1.25 is "one frequency" -> PD phaser at
    ``sqrt(f1 f2)``; <= 4 is a small band -> FIR Hilbert phaser (its delay
    ``(N-1)/2`` samples enters the loop and the gain search sees it);
    otherwise the phase lead, refined, of the smallest order meeting
    ``angle_tolerance_deg`` (:data:`~phaser_ros.core.phasers.LEAD_TOLERANCE_DEG_PER_DEG`).
    Fixed angle: the lag at the nominal amplitude; variable table: all lags.

    Step 4, the loop.  The controller is
    ``u = sat(Φ[kff·r + R[K (e + 2π fi ∫_leak e)]])``
    (:class:`~phaser_ros.core.control.PhaserController`) with ``kff = 1/g``,
    ``g`` the quasistatic gain at the nominal amplitude: the feed-forward
    carries the tracking, the phaser in tandem with the plant removes its
    lag for the feed-forward and the feedback alike.  A small grid of
    structures is searched:

    * roll-off ``R`` on the feedback: none, or 2nd-order Butterworth at six
      frequencies from ``max(3 f2, 10 f_op,max)`` to ``0.4 rate_hz``;
    * integral action: slow and pure (``fi = f_op,min · tan(ψ/2)``), or a
      leaky integrator -- a lag compensator -- with leak
      ``fl = {1, 2, 4} · f_op,max / tan ψ`` and low-frequency boost
      ``1 + fi/fl`` in 2..128;

    where ``ψ`` is the in-band phase the controller may add (see
    ``rotation_fraction``; structures whose PI part and roll-off exceed it
    anywhere in the operating range are discarded).  For each, the largest
    ``K`` meeting the margins (gain margin on every amplitude row, phase
    margin and sensitivity at the design amplitude) and at most the command
    authority -- a reference step over the nominal range must not saturate
    the proportional path on top of the feed-forward -- is found by
    bisection; the structure with the largest ``min |1 + L|`` over the
    operating range wins (within 2 %, the simpler one).  The same loop
    without the phaser (``gain_only``) is analysed too and its margins
    recorded in ``notes``.
    """
    from .identification import phase_table
    from .phasers import LeadPhaser, HilbertPhaser, PDPhaser

    fs = rate_hz if rate_hz is not None else _get(preset, "fs_hz",
                                                  getattr(response, "fs_hz", None))
    fs = _fin("rate_hz", fs)
    band = band_hz if band_hz is not None else _get(preset, "band_hz")
    if band is None:
        raise ValueError("band_hz is required (no preset given)")
    f1, f2 = (_fin("band_hz", b) for b in band)
    if not 0 < f1 < f2 < fs / 2:
        raise ValueError(f"band_hz must satisfy 0 < f1 < f2 < rate_hz/2, got {band!r}")
    band = (f1, f2)
    if operating_hz is None:
        tf = _get(preset, "test_frequencies_hz")
        operating_hz = (min(tf), max(tf)) if tf else band
    f_lo, f_hi = (_fin("operating_hz", v) for v in operating_hz)
    if not 0 < f_lo <= f_hi < fs / 2:
        raise ValueError(
            f"operating_hz must satisfy 0 < lo <= hi < rate_hz/2, got {operating_hz!r}")
    # step 2: the quasistatic range -- where the nominal-amplitude phase is
    # flat (within flat_tol_deg of its low-frequency value) -- inside the band
    fr_all = np.asarray(response.frequencies_hz, dtype=float)
    amps_all = np.asarray(response.amplitudes, dtype=float)
    i0 = int(np.argmin(np.abs(amps_all - (nominal_amplitude if nominal_amplitude is not None
                                         else _get(preset, "nominal_amplitude",
                                                   float(np.median(amps_all)))))))
    in_b = (fr_all >= f1 * (1 - 1e-9)) & (fr_all <= f2 * (1 + 1e-9))
    if not np.any(in_b):
        raise ValueError(f"no measured frequency inside band_hz={band!r}")
    fq = fr_all[in_b]
    pq = np.atleast_2d(np.asarray(response.phase_deg, dtype=float))[i0][in_b]
    srt = np.argsort(fq)
    fq, pq = fq[srt], pq[srt]
    n_flat = 1
    while n_flat < fq.size and abs(pq[n_flat] - pq[0]) <= flat_tol_deg:
        n_flat += 1
    q1, q2 = float(fq[0]), float(fq[n_flat - 1])
    table = phase_table(response, (q1, q2))
    amps = np.asarray(table.amplitudes, dtype=float)
    lags = np.asarray(table.lag_deg, dtype=float)
    a0 = nominal_amplitude if nominal_amplitude is not None else _get(
        preset, "nominal_amplitude", float(amps[len(amps) // 2]))
    a0 = _fin("nominal_amplitude", a0)
    if command_limits is None:
        lim = _get(preset, "command_limit")
        if lim is None:
            raise ValueError("command_limits is required (no preset given)")
        command_limits = (-float(lim), float(lim))
    c_lo, c_hi = (_fin("command_limits", v) for v in command_limits)
    f_op_c = math.sqrt(f_lo * f_hi)
    delay_deg = 360.0 * f_op_c / fs if compensate_delay else 0.0
    lag0 = float(np.interp(a0, amps, lags))
    angles = lags + delay_deg
    angle0 = lag0 + delay_deg
    spread = float(lags.max() - lags.min()) if lags.size > 1 else 0.0
    auto_mode = "variable" if (lags.size > 1 and spread > variable_threshold_deg) else "fixed"
    if mode is None:
        mode = auto_mode
    elif mode not in ("fixed", "variable"):
        raise ValueError(f"mode must be None, 'fixed' or 'variable', got {mode!r}")
    elif mode == "variable" and lags.size < 2:
        raise ValueError("mode 'variable' needs a response with at least two amplitudes")

    # step 3: implementation
    ratio = f2 / f1
    if angle_tolerance_deg is None:
        angle_tolerance_deg = max(0.05, 0.01 * float(np.max(np.abs(angles))))
    order = _lead_order(angles, band, angle_tolerance_deg)
    implementation = "lead"
    if ratio <= 1.25:
        implementation, mode = "pd", "pd"
    elif ratio <= 4.0:
        implementation, mode = "hilbert", "hilbert"

    # in-band gain at the nominal amplitude -> feed-forward
    fr = np.asarray(response.frequencies_hz, dtype=float)
    inband = (fr >= q1 * (1 - 1e-9)) & (fr <= q2 * (1 + 1e-9))
    g_rows = np.atleast_2d(np.asarray(response.gain, dtype=float))
    g_band = np.array([float(np.mean(row[inband])) for row in g_rows])
    g0 = float(np.interp(a0, amps, g_band)) if amps.size > 1 else float(g_band[0])
    if not g0 > 0:
        raise ValueError(f"in-band plant gain at the nominal amplitude must be > 0, got {g0!r}")
    kff = 1.0 / g0

    # frequency grid and the plant (nominal for performance, worst case for margins)
    grid = np.geomspace(min(f1, f_lo) / 3.0, 0.499 * fs, int(n_grid))
    p_nom = _nominal_row(response, a0, grid)
    p_nom = np.where(np.isnan(p_nom), 0.0, p_nom)
    p_rows = plant_rows(response, loop_responses, a0, grid)
    zinv = np.exp(-2j * np.pi * grid / fs)
    f_meas_max = max(float(np.max(r.frequencies_hz)) for r in [response, *loop_responses])

    # phasers: worst case over the angles used (largest and smallest angle)
    if implementation == "lead":
        used = {float(angles.min()), float(angles.max()), angle0} if mode == "variable" else {
            angle0}
        phis = [LeadPhaser(a, band, order, fs, refine=True).frequency_response(grid)
                for a in sorted(used)]
        phi_nom = LeadPhaser(angle0, band, order, fs, refine=True).frequency_response(grid)
    elif implementation == "pd":
        phi_nom = PDPhaser(angle0, math.sqrt(f1 * f2), fs).frequency_response(grid)
        phis = [phi_nom]
    else:
        phi_nom = HilbertPhaser(angle0, fs, band_hz=band).frequency_response(grid)
        phis = [phi_nom]
    one = np.ones_like(grid, dtype=complex)
    op = (grid >= f_lo * (1 - 1e-9)) & (grid <= f_hi * (1 + 1e-9))
    if not np.any(op):
        op = np.argmin(np.abs(grid - f_op_c)) == np.arange(grid.size)

    # command authority on the proportional gain
    a_ref = g0 * a0
    u_lim = min(abs(c_lo), abs(c_hi))
    ff_peak = kff * a_ref * float(np.max(np.abs(phi_nom[op])))
    k_auth = (u_lim - ff_peak) / (2.0 * a_ref)
    if not k_auth > 0:
        raise ValueError(f"no command headroom: the feed-forward alone needs {ff_peak!r} of the "
                         f"limit {u_lim!r}")

    gm_req = 10.0 ** (gain_margin_db / 20.0)

    def pi_part(k, fi, fl):
        if fi <= 0:
            return k * one
        a = math.exp(-2 * math.pi * fl / fs)
        return k + k * 2 * math.pi * fi / fs / (1.0 - a * zinv)

    def ok(L):
        m = loop_margins(L, grid)
        return (m["gain_margin"] >= gm_req and m["phase_margin_deg"] >= phase_margin_deg
                and m["sensitivity_peak"] <= sensitivity_peak_max), m

    rolloffs: list[float | None] = [None]
    lo_r = max(3.0 * f2, 10.0 * f_hi)
    if lo_r < 0.4 * fs:
        rolloffs += [float(v) for v in np.geomspace(lo_r, 0.4 * fs, 6)]
    # bound on the controller's in-band phase (see rotation_fraction)
    eps_max = float(np.max(np.abs(kff * g_band - 1.0)))
    phi_min = float(np.min(np.abs(lags)))
    psi_deg = float(max_controller_phase_deg)
    if eps_max > 0 and phi_min > 0:
        ratio_r = rotation_fraction * math.radians(phi_min) / eps_max
        if ratio_r < 1.0:
            psi_deg = min(psi_deg, math.degrees(math.asin(ratio_r)))
    psi = math.radians(psi_deg)
    fl_min = f_hi / math.tan(psi)
    structures = [(f_lo * math.tan(psi / 2.0), 0.0, 1.0)]  # (fi, fl, boost): slow pure integral
    for fl in (fl_min, 2.0 * fl_min, 4.0 * fl_min):
        for b in (2, 4, 8, 16, 32, 64, 128):
            structures.append(((b - 1) * fl, fl, float(b)))
    from .control import Rolloff

    best = None
    for ro in rolloffs:
        rr = one if ro is None else Rolloff(ro, fs, 2).frequency_response(grid)
        for fi, fl, boost in structures:
            if fi >= fs / 2 or fl >= fs / 2:
                continue
            c_shape = pi_part(1.0, fi, fl) * rr
            if np.max(np.abs(np.angle(c_shape[op]))) > psi + 1e-12:
                continue

            def feasible(k):
                c = pi_part(k, fi, fl) * rr * zinv
                for ph in phis:
                    cp = c * ph
                    if not ok(cp * p_rows[0])[0]:  # design amplitude: all margins
                        return False, None
                    for row in p_rows[1:]:  # every other amplitude: no limit cycle
                        if loop_margins(cp * row, grid)["gain_margin"] < gm_req:
                            return False, None
                return True, None

            lo_k, hi_k = 0.0, k_auth
            good, _ = feasible(hi_k)
            if good:
                k = hi_k
                limit = "command authority"
            else:
                for _ in range(24):
                    mid = 0.5 * (lo_k + hi_k)
                    if feasible(mid)[0]:
                        lo_k = mid
                    else:
                        hi_k = mid
                k = lo_k
                limit = "stability margins"
            if k <= 0:
                continue
            c = pi_part(k, fi, fl) * rr
            l_nom = c * phi_nom * p_nom * zinv
            score = float(np.min(np.abs(1.0 + l_nom[op])))
            key = (score, -(ro is not None), -boost)
            if best is None or score > best[0][0] * 1.02 or (
                    score >= best[0][0] / 1.02 and key[1:] > best[0][1:]):
                best = (key, dict(k=k, fi=fi, fl=fl, boost=boost, rolloff=ro, limit=limit))
    if best is None:
        raise ValueError("no loop gain meets the stability margins on the measured plant")
    sel = best[1]
    rr = one if sel["rolloff"] is None else Rolloff(sel["rolloff"], fs, 2).frequency_response(grid)
    c = pi_part(sel["k"], sel["fi"], sel["fl"]) * rr
    m_phaser = _worst([loop_margins(c * ph * p_rows[0] * zinv, grid) for ph in phis])
    m_phaser["gain_margin"] = min(loop_margins(c * ph * row * zinv, grid)["gain_margin"]
                                  for ph in phis for row in p_rows)
    m_gain = loop_margins(c * p_rows[0] * zinv, grid)
    m_gain["gain_margin"] = min(loop_margins(c * row * zinv, grid)["gain_margin"]
                                for row in p_rows)
    l_nom = c * phi_nom * p_nom * zinv
    # table abscissa in the units of the scheduling signal
    if magnitude_source == "reference":
        sched = g_band * amps
        if np.any(np.diff(sched) <= 0):
            raise ValueError(
                "the output amplitude g(A)·A is not increasing over the identified amplitudes "
                f"({sched.tolist()!r}); schedule on magnitude_source='input' instead")
    else:
        sched = amps
    dead = (0.01 * float(sched.min()) if estimator_dead_band is None
            else _fin("estimator_dead_band", estimator_dead_band))
    notes = {
        "implementation": implementation,
        "recommended_mode": auto_mode,
        "identified_amplitudes": [float(a) for a in amps],
        "identified_lag_deg": [float(v) for v in lags],
        "quasistatic_hz": [float(q1), float(q2)],
        "lag_at_nominal_deg": lag0,
        "delay_compensation_deg": delay_deg,
        "inband_gain": g0,
        "operating_hz": [f_lo, f_hi],
        "loop_gain_limited_by": sel["limit"],
        "max_controller_phase_deg": psi_deg,
        "feedforward_gain_error_max": eps_max,
        "command_authority_gain": k_auth,
        "low_frequency_boost": sel["boost"],
        "min_return_difference_in_operating_range": float(np.min(np.abs(1 + l_nom[op]))),
        "gain_margin_db": 20 * math.log10(m_phaser["gain_margin"]) if math.isfinite(
            m_phaser["gain_margin"]) else math.inf,
        "phase_margin_deg": m_phaser["phase_margin_deg"],
        "crossover_hz": m_phaser["crossover_hz"],
        "sensitivity_peak": m_phaser["sensitivity_peak"],
        "gain_only_gain_margin_db": 20 * math.log10(m_gain["gain_margin"]) if math.isfinite(
            m_gain["gain_margin"]) else math.inf,
        "gain_only_phase_margin_deg": m_gain["phase_margin_deg"],
        "margin_data_up_to_hz": f_meas_max,
    }
    return ControllerConfig(
        rate_hz=fs,
        mode=mode,
        loop_gain=float(sel["k"]),
        integral_hz=float(sel["fi"]),
        integral_leak_hz=float(sel["fl"]),
        feedforward_gain=kff,
        band_hz=band,
        order=order,
        refine=True,
        angle_deg=float(angle0),
        table_amplitudes=tuple(float(a) for a in sched),
        table_angles_deg=tuple(float(a) for a in angles),
        magnitude_estimator=magnitude_estimator,
        magnitude_source=magnitude_source,
        estimator_dead_band=dead,
        interpolation="pchip",
        command_min=c_lo,
        command_max=c_hi,
        rolloff_hz=float(sel["rolloff"] or 0.0),
        rolloff_order=2,
        anti_windup=True,
        pd_frequency_hz=math.sqrt(f1 * f2),
        hilbert_numtaps=0,
        notes=notes,
    )
