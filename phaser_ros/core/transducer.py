"""Transducer model of the paper's Fig. 6 and the ``sma`` / ``piezo`` presets.

Signal chain of :class:`Transducer` (every stage optional)::

    u -> input saturation -> dead band -> [dynamics, dynamics_at='input'] -> v
    z = H[v] + linear_gain * F(s) v          (Fig. 6: hysteresis || linear filter)
    z -> [dynamics, dynamics_at='output'] -> output saturation -> + offset + noise -> y

``H`` is a :class:`~phaser_ros.core.preisach.PreisachOperator`, ``F(s)`` an
optional analog filter (``F = 1`` when absent) and the dynamics an analog
low-pass or resonance.  Analog parts are discretised at ``fs_hz`` with the
bilinear (Tustin) transform, optionally pre-warped, and streamed as direct
form II transposed recursions on plain Python floats.

Presets (:data:`PRESETS`, :func:`make_transducer`), calibrated with
:mod:`phaser_ros.core.identification` (see ``tests/test_identification.py``):

* ``sma`` -- antagonist shape-memory-alloy pair: thermal first-order
  low-pass (the current heats the wires: it sits at the *input* of the
  hysteresis), asymmetric hysteresis-dominated loops, input dead band and
  output saturation both active at the nominal amplitude; quasistatic
  first-harmonic lag 38 deg.  As in a real SMA, the inside of the major
  loop is flat: after a reversal the hysteretic output does not move until
  the drive has travelled ``2 * coercivity`` (0.756); only the 0.05 linear
  branch responds to smaller reversals, against a major-branch slope up to
  2.4 -- a strongly amplitude-dependent local gain that a feedback loop
  must tolerate.
* ``piezo`` -- PZT bimorph: mostly linear (hysteresis a small fraction),
  symmetric Rayleigh-like loops whose lag grows from 1.5 deg to 4 deg over
  a 1:7 amplitude range, flat phase over more than two decades, then a
  sharp but damped mechanical resonance.

Amplitudes are *peak* values (not peak-to-peak) throughout.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .checks import finite
from scipy import signal

from .preisach import GaussianEverett, PreisachOperator, SumEverett

__all__ = [
    "discretize",
    "Transducer",
    "PresetInfo",
    "PRESETS",
    "vary_params",
    "make_transducer",
]


def _limits(name: str, value) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be None or (lo, hi), got {value!r}") from None
    lo = finite(f"{name}[0]", lo)
    hi = finite(f"{name}[1]", hi)
    if not lo < hi:
        raise ValueError(f"{name} needs lo < hi, got {value!r}")
    return lo, hi


def _analog_tf(system, name: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        parts = tuple(system)
    except TypeError:
        raise ValueError(f"{name} must be analog (b, a) or (z, p, k), got {system!r}") from None
    if len(parts) == 2:
        b = np.atleast_1d(np.asarray(parts[0], dtype=float))
        a = np.atleast_1d(np.asarray(parts[1], dtype=float))
    elif len(parts) == 3:
        b, a = signal.zpk2tf(np.atleast_1d(parts[0]), np.atleast_1d(parts[1]), parts[2])
        b = np.real_if_close(np.atleast_1d(b)).astype(float)
        a = np.real_if_close(np.atleast_1d(a)).astype(float)
    else:
        raise ValueError(f"{name} must be analog (b, a) or (z, p, k), got {system!r}")
    if not (np.all(np.isfinite(b)) and np.all(np.isfinite(a))):
        raise ValueError(f"{name} coefficients must be finite, got b={b!r}, a={a!r}")
    b = np.trim_zeros(b, "f")
    a = np.trim_zeros(a, "f")
    if a.size == 0 or b.size == 0:
        raise ValueError(f"{name} has an empty numerator or denominator: b={b!r}, a={a!r}")
    if b.size > a.size:
        raise ValueError(f"{name} must be proper (deg b <= deg a), got b={b!r}, a={a!r}")
    poles = np.roots(a)
    if poles.size and np.any(poles.real >= 0.0):
        raise ValueError(f"{name} must be stable (poles in the open left half plane), "
                         f"got poles {poles!r}")
    return b, a


def discretize(system, fs_hz: float, prewarp_hz: float | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Discretise an analog filter with the bilinear (Tustin) transform.

    Parameters
    ----------
    system : tuple
        Analog ``(b, a)`` polynomials in ``s`` (rad/s) or ``(z, p, k)``.
        Must be proper and stable.
    fs_hz : float
        Sampling rate (Hz).
    prewarp_hz : float, optional
        Frequency (Hz, below Nyquist) at which the discrete response equals
        the analog one exactly; default no pre-warping.

    Returns
    -------
    b, a : ndarray
        Discrete coefficients (``a[0] == 1``), same order as the analog filter.
    """
    fs = finite("fs_hz", fs_hz)
    if fs <= 0.0:
        raise ValueError(f"fs_hz must be > 0, got {fs!r}")
    b, a = _analog_tf(system, "system")
    if prewarp_hz is None:
        k = 2.0 * fs
    else:
        f0 = finite("prewarp_hz", prewarp_hz)
        if not 0.0 < f0 < 0.5 * fs:
            raise ValueError(f"prewarp_hz must be in (0, fs/2) = (0, {0.5 * fs!r}), got {f0!r}")
        w0 = 2.0 * math.pi * f0
        k = w0 / math.tan(w0 / (2.0 * fs))
    n = a.size - 1
    b = np.concatenate([np.zeros(a.size - b.size), b])
    bd, ad = signal.bilinear(b, a, fs=k / 2.0)
    bd = np.concatenate([np.zeros(n + 1 - bd.size), bd]) if bd.size < n + 1 else bd
    return bd / ad[0], ad / ad[0]


class _Stream:
    """Direct form II transposed recursion on plain floats."""

    __slots__ = ("b", "a", "z", "n", "b_np", "a_np")

    def __init__(self, b: np.ndarray, a: np.ndarray) -> None:
        self.b_np = np.asarray(b, dtype=float)
        self.a_np = np.asarray(a, dtype=float)
        self.b = self.b_np.tolist()
        self.a = self.a_np.tolist()
        self.n = len(self.a) - 1
        self.z = [0.0] * self.n

    @property
    def dc_gain(self) -> float:
        return float(np.sum(self.b_np) / np.sum(self.a_np))

    def reset(self, x0: float = 0.0) -> float:
        """Steady state for a constant input ``x0``; returns the output."""
        y0 = self.dc_gain * x0
        b, a, n = self.b, self.a, self.n
        z = [0.0] * n
        acc = 0.0
        for i in range(n, 0, -1):
            acc += b[i] * x0 - a[i] * y0
            z[i - 1] = acc
        self.z = z
        return y0

    def step(self, x: float) -> float:
        z = self.z
        b = self.b
        a = self.a
        y = b[0] * x + z[0] if self.n else b[0] * x
        n = self.n
        for i in range(n - 1):
            z[i] = b[i + 1] * x - a[i + 1] * y + z[i + 1]
        if n:
            z[n - 1] = b[n] * x - a[n] * y
        return y

    def run(self, x: np.ndarray) -> np.ndarray:
        if not self.n:
            return self.b[0] * x
        y, zf = signal.lfilter(self.b_np, self.a_np, x, zi=np.asarray(self.z))
        self.z = zf.tolist()
        return y


class Transducer:
    """Hysteretic transducer of Fig. 6 with saturation, dead band and dynamics.

    Parameters
    ----------
    hysteresis : PreisachOperator, Everett or None
        Rate-independent hysteresis ``H`` (an Everett object is wrapped in a
        :class:`PreisachOperator` starting at negative saturation); ``None``
        for a purely linear plant.
    linear_gain : float
        Gain of the linear branch in parallel with ``H`` (output units per
        input unit).
    linear_filter : tuple, optional
        Analog ``F(s)`` of the linear branch, ``(b, a)`` or ``(z, p, k)`` in
        rad/s; the branch is ``linear_gain * F(s)``.  Requires
        ``linear_gain != 0``.
    dynamics : tuple, optional
        Analog plant dynamics ``D(s)`` (``(b, a)`` or zpk, rad/s), e.g. a
        thermal low-pass or a mechanical resonance.
    fs_hz : float
        Sampling rate of :meth:`step` (Hz).
    input_saturation, output_saturation : (float, float), optional
        Physical limits ``(lo, hi)`` on the command (driver) and on the
        output (mechanical stops); input / output units.
    dead_band : float
        Half width of the input dead zone (input units): ``|u| <= dead_band``
        produces no drive, beyond it the drive is ``u -+ dead_band``.
    noise_std : float
        Standard deviation of additive Gaussian sensor noise (output units).
    seed : int, optional
        Seed of the noise generator (``random.Random``); ``None`` = fresh.
    offset : float
        Constant added to the output (output units).
    dynamics_at : {'output', 'input'}
        Where ``D(s)`` acts: on the summed output (piezo resonance) or on the
        drive before ``H`` (SMA: current -> temperature -> strain).
    prewarp_hz : float, optional
        Pre-warping frequency (Hz) of the Tustin discretisation of
        ``D(s)`` (e.g. the resonance); ``F(s)`` is not pre-warped.

    Examples
    --------
    >>> from phaser_ros.core.preisach import UniformEverett
    >>> plant = Transducer(UniformEverett(-1.0, 1.0, 0.5), linear_gain=1.0, fs_hz=100.0)
    >>> y = plant.simulate(np.sin(np.linspace(0.0, 6.0, 50)))
    """

    def __init__(
        self,
        hysteresis=None,
        linear_gain: float = 0.0,
        linear_filter=None,
        dynamics=None,
        fs_hz: float = 1000.0,
        input_saturation=None,
        output_saturation=None,
        dead_band: float = 0.0,
        noise_std: float = 0.0,
        seed: int | None = None,
        offset: float = 0.0,
        dynamics_at: str = "output",
        prewarp_hz: float | None = None,
    ) -> None:
        if hysteresis is not None and not isinstance(hysteresis, PreisachOperator):
            if hasattr(hysteresis, "value") and hasattr(hysteresis, "u_min"):
                hysteresis = PreisachOperator(hysteresis)
            elif not (hasattr(hysteresis, "step") and hasattr(hysteresis, "reset")):
                raise ValueError(f"hysteresis must be a PreisachOperator, an Everett or None, "
                                 f"got {hysteresis!r}")
        self.hysteresis = hysteresis
        self.fs_hz = finite("fs_hz", fs_hz)
        if self.fs_hz <= 0.0:
            raise ValueError(f"fs_hz must be > 0, got {self.fs_hz!r}")
        self.linear_gain = finite("linear_gain", linear_gain)
        if linear_filter is not None and self.linear_gain == 0.0:
            raise ValueError("linear_filter given with linear_gain=0.0: the branch would be "
                             "zero; set linear_gain (the branch is linear_gain * F(s))")
        self._lin = (None if linear_filter is None
                     else _Stream(*discretize(linear_filter, self.fs_hz)))
        if dynamics_at not in ("output", "input"):
            raise ValueError(f"dynamics_at must be 'output' or 'input', got {dynamics_at!r}")
        self.dynamics_at = dynamics_at
        self._dyn = (None if dynamics is None
                     else _Stream(*discretize(dynamics, self.fs_hz, prewarp_hz)))
        self.input_saturation = _limits("input_saturation", input_saturation)
        self.output_saturation = _limits("output_saturation", output_saturation)
        self.dead_band = finite("dead_band", dead_band)
        if self.dead_band < 0.0:
            raise ValueError(f"dead_band must be >= 0, got {self.dead_band!r}")
        self.noise_std = finite("noise_std", noise_std)
        if self.noise_std < 0.0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std!r}")
        self.offset = finite("offset", offset)
        self.seed = seed
        self._rng = random.Random(seed)
        self.reset()

    # -- state ----------------------------------------------------------------
    def reset(self, u0: float = 0.0) -> float:
        """Reset: hysteresis to its initial state, then at rest under ``u0``.

        The filters are put in the steady state of a constant command
        ``u0`` (input units) and the hysteresis is moved from its initial
        state to the corresponding drive.  The noise generator restarts
        from ``seed`` (when one was given).

        Returns
        -------
        float
            The noise-free output at rest (output units).
        """
        u0 = finite("u0", u0)
        self._rng = random.Random(self.seed)
        v = self._front(u0)
        if self._dyn is not None and self.dynamics_at == "input":
            v = self._dyn.reset(v)
        z = 0.0
        if self.hysteresis is not None:
            self.hysteresis.reset()
            z = self.hysteresis.step(v)
        if self._lin is not None:
            z += self.linear_gain * self._lin.reset(v)
        else:
            z += self.linear_gain * v
        if self._dyn is not None and self.dynamics_at == "output":
            z = self._dyn.reset(z)
        return self._back(z)

    def _front(self, u: float) -> float:
        sat = self.input_saturation
        if sat is not None:
            u = sat[0] if u < sat[0] else (sat[1] if u > sat[1] else u)
        d = self.dead_band
        if d:
            u = u - d if u > d else (u + d if u < -d else 0.0)
        return u

    def _back(self, z: float) -> float:
        sat = self.output_saturation
        if sat is not None:
            z = sat[0] if z < sat[0] else (sat[1] if z > sat[1] else z)
        return z + self.offset

    # -- evaluation -------------------------------------------------------------
    def step(self, u: float) -> float:
        """Advance one sample: command ``u`` (input units) -> output (output units).

        Raises
        ------
        ValueError
            If ``u`` is NaN or infinite.
        """
        u = float(u)
        if not math.isfinite(u):
            raise ValueError(f"command sample must be finite, got {u!r}")
        u = self._front(u)
        dyn = self._dyn
        at_input = self.dynamics_at == "input"
        if dyn is not None and at_input:
            u = dyn.step(u)
        hyst = self.hysteresis
        z = hyst.step(u) if hyst is not None else 0.0
        lin = self._lin
        z += self.linear_gain * (lin.step(u) if lin is not None else u)
        if dyn is not None and not at_input:
            z = dyn.step(z)
        y = self._back(z)
        if self.noise_std:
            y += self._rng.gauss(0.0, self.noise_std)
        return y

    def simulate(self, u) -> np.ndarray:
        """Run the plant over a command array (state carries over).

        Same result as calling :meth:`step` on each sample (to rounding);
        the linear stages run vectorised.

        Parameters
        ----------
        u : array_like
            Command samples (input units), 1-D, at ``fs_hz``.

        Returns
        -------
        ndarray
            Output samples (output units).
        """
        x = np.asarray(u, dtype=float).ravel()
        bad = ~np.isfinite(x)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"command sample must be finite, got {x[i]!r} at index {i}")
        if x.size == 0:
            return x.copy()
        if self.input_saturation is not None:
            x = np.clip(x, *self.input_saturation)
        d = self.dead_band
        if d:
            x = np.where(x > d, x - d, np.where(x < -d, x + d, 0.0))
        dyn = self._dyn
        if dyn is not None and self.dynamics_at == "input":
            x = dyn.run(x)
        z = (self.hysteresis.simulate(x) if self.hysteresis is not None
             else np.zeros_like(x))
        if self._lin is not None:
            z = z + self.linear_gain * self._lin.run(x)
        else:
            z = z + self.linear_gain * x
        if dyn is not None and self.dynamics_at == "output":
            z = dyn.run(z)
        if self.output_saturation is not None:
            z = np.clip(z, *self.output_saturation)
        y = z + self.offset
        if self.noise_std:
            g = self._rng.gauss
            s = self.noise_std
            y = y + np.fromiter((g(0.0, s) for _ in range(y.size)), dtype=float, count=y.size)
        return y

    def __call__(self, u) -> np.ndarray:
        """Fresh run: :meth:`reset` then :meth:`simulate` (for identification)."""
        self.reset()
        return self.simulate(u)


# ---------------------------------------------------------------------------
# presets
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class PresetInfo:
    """Description of a transducer preset.

    Attributes
    ----------
    name : str
        Preset key in :data:`PRESETS`.
    fs_hz : float
        Default plant / controller rate (Hz).
    amplitudes : tuple of float
        Identification amplitudes, peak command (input units).
    nominal_amplitude : float
        Nominal peak command (input units).
    test_frequencies_hz : tuple of float
        Frequencies of the paper's tests (Hz).
    band_hz : (float, float)
        Operational band for the phaser (Hz).
    command_limit : float
        Driver limit on ``|u|`` (input units); the plant saturates there.
    nominal_command_limit : float
        Largest command of normal open-loop operation (input units).
    resonance_hz : float or None
        Mechanical resonance (Hz).
    description : str
        One paragraph.
    lag_deg : tuple of float
        Calibrated quasistatic first-harmonic lag per amplitude (degrees),
        measured by stepped sine at ``calibration_frequency_hz``.
    calibration_frequency_hz : float
        Frequency of the lag calibration (Hz).
    output_limits : (float, float) or None
        Output saturation (output units).
    dead_band : float
        Input dead band (input units).
    noise_std : float
        Default sensor noise of :func:`make_transducer` (output units).
    damping_ratio : float or None
        Damping ratio of the resonance.
    cutoff_hz : float or None
        Corner of the thermal low-pass (Hz).
    params : dict
        Constructor arguments (see :func:`make_transducer`).
    """

    name: str
    fs_hz: float
    amplitudes: tuple
    nominal_amplitude: float
    test_frequencies_hz: tuple
    band_hz: tuple
    command_limit: float
    nominal_command_limit: float
    resonance_hz: float | None
    description: str
    lag_deg: tuple = ()
    calibration_frequency_hz: float = 0.0
    output_limits: tuple | None = None
    dead_band: float = 0.0
    noise_std: float = 0.0
    damping_ratio: float | None = None
    cutoff_hz: float | None = None
    params: dict = field(default_factory=dict)


def _sma_params() -> dict[str, Any]:
    return dict(
        everett=dict(weight=1.0, centre=0.05, spread=(0.2, 0.35), coercivity=0.378,
                     coercivity_scale=0.2, u_min=-1.0, u_max=1.0),
        initial="negative_saturation",
        linear_gain=0.05,
        cutoff_hz=2.0,
        input_saturation=(-10.0, 10.0),
        output_saturation=(-0.68, 0.55),
        dead_band=0.1,
        offset=0.0,
    )


def _piezo_params() -> dict[str, Any]:
    return dict(
        everett=dict(weight=2.2, centre=0.0, spread=3.0, coercivity=0.0,
                     coercivity_scale=2.0, u_min=-5.0, u_max=5.0),
        initial="demagnetized",
        linear_gain=1.0,
        resonance_hz=200.0,
        damping_ratio=0.05,
        input_saturation=(-5.0, 5.0),
    )


def _everett(spec):
    """GaussianEverett from a dict of its arguments, SumEverett from a list of them."""
    if isinstance(spec, dict):
        return GaussianEverett(**spec)
    return SumEverett(*(GaussianEverett(**part) for part in spec))


def _build(name: str, params: dict[str, Any], fs_hz: float, noise_std: float,
           seed: int | None) -> Transducer:
    op = PreisachOperator(_everett(params["everett"]), initial=params["initial"])
    if name == "sma":
        wc = 2.0 * math.pi * params["cutoff_hz"]
        return Transducer(op, linear_gain=params["linear_gain"], dynamics=([wc], [1.0, wc]),
                          dynamics_at="input", prewarp_hz=params["cutoff_hz"], fs_hz=fs_hz,
                          input_saturation=params["input_saturation"],
                          output_saturation=params["output_saturation"],
                          dead_band=params["dead_band"], offset=params["offset"],
                          noise_std=noise_std, seed=seed)
    wn = 2.0 * math.pi * params["resonance_hz"]
    zeta = params["damping_ratio"]
    prewarp = params["resonance_hz"] if params["resonance_hz"] < 0.5 * fs_hz else None
    return Transducer(op, linear_gain=params["linear_gain"],
                      dynamics=([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn]),
                      dynamics_at="output", prewarp_hz=prewarp, fs_hz=fs_hz,
                      input_saturation=params["input_saturation"],
                      noise_std=noise_std, seed=seed)


PRESETS: dict[str, PresetInfo] = {
    "sma": PresetInfo(
        name="sma",
        fs_hz=200.0,
        amplitudes=(0.7, 0.85, 1.0, 1.2, 1.4),
        nominal_amplitude=1.0,
        test_frequencies_hz=(0.01, 0.1),
        band_hz=(0.005, 0.5),
        command_limit=10.0,
        nominal_command_limit=1.4,
        resonance_hz=None,
        description=(
            "Antagonist shape-memory-alloy pair (paper Sec. VIII-A). Command: normalised "
            "heating current, nominal amplitude 1.0 peak; the driver accepts up to 10.0 "
            "briefly (input saturation), i.e. headroom for a closed loop to push the slow "
            "thermal response. Chain: input saturation -> dead band 0.1 -> thermal "
            "first-order low-pass 2 Hz -> asymmetric Preisach (split-normal bias, "
            "coercivity 0.378) + 0.05 linear -> output saturation (-0.68, 0.55). "
            "Quasistatic first-harmonic lag 38 deg at the nominal amplitude; the lag "
            "falls with amplitude as the loops saturate. Hysteresis dominated; minor "
            "reversals below 0.76 (drive units) see only the 0.05 linear slope."),
        lag_deg=(48.9, 42.8, 38.0, 31.4, 26.5),
        calibration_frequency_hz=0.01,
        output_limits=(-0.68, 0.55),
        dead_band=0.1,
        noise_std=0.0,
        damping_ratio=None,
        cutoff_hz=2.0,
        params=_sma_params(),
    ),
    "piezo": PresetInfo(
        name="piezo",
        fs_hz=1000.0,
        amplitudes=(0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5),
        nominal_amplitude=1.0,
        test_frequencies_hz=(0.5, 1.0),
        band_hz=(0.1, 10.0),
        command_limit=5.0,
        nominal_command_limit=3.5,
        resonance_hz=200.0,
        description=(
            "PZT bimorph (paper Sec. VIII-B). Command: drive voltage (normalised), "
            "amplitudes 0.5..3.5 peak (1:7), amplifier limit 5.0. Chain: input "
            "saturation -> symmetric Rayleigh-like Preisach (Gaussian bias spread 3, "
            "coercivity scale 2, weight 2.2) + unit linear gain -> lightly damped "
            "resonance 200 Hz (zeta 0.05, +20 dB peak). Mostly linear: hysteresis is "
            "6 % (A=0.5) to 22 % (A=3.5) of the output; lag 1.5 deg at A=0.5 rising to "
            "4 deg at A=3.5, phase flat within 0.3 deg from DC to about 10 Hz."),
        lag_deg=(1.47, 2.46, 3.13, 3.56, 3.82, 3.96, 4.01),
        calibration_frequency_hz=0.1,
        output_limits=None,
        dead_band=0.0,
        noise_std=0.0,
        damping_ratio=0.05,
        cutoff_hz=None,
        params=_piezo_params(),
    ),
}
"""Transducer presets; see :class:`PresetInfo` and :func:`make_transducer`."""


#: relative spread of the Preisach parameters drawn by ``make_transducer(weights_seed=...)``
WEIGHTS_SPREAD = 0.25


def _scaled(value, factor: float):
    """``value`` (a number or a tuple of numbers) times ``factor``."""
    if isinstance(value, (tuple, list)):
        return tuple(factor * v for v in value)
    return factor * value


def vary_params(params: dict[str, Any], gain: float = 1.0,
                weights_seed: int | None = None) -> dict[str, Any]:
    """A preset's plant parameters with the output scaled and the Preisach weights varied.

    Parameters
    ----------
    params : dict
        A preset's ``PresetInfo.params`` (not modified).
    gain : float
        Output gain (output units per preset output unit), > 0: the
        hysteresis weight, the linear gain, the output saturation and the
        offset are multiplied by it, so the plant's output is ``gain`` times
        the preset's for every input.
    weights_seed : int, optional
        Seed (``numpy.random.default_rng``) of a draw that multiplies each
        Gaussian Everett part's ``weight``, ``spread`` and
        ``coercivity_scale`` by independent factors uniform in
        ``[1 - WEIGHTS_SPREAD, 1 + WEIGHTS_SPREAD]``: a plant of the same
        kind whose hysteresis differs (another channel, another unit);
        ``None`` = the preset's weights.

    Returns
    -------
    dict
        The new parameters.

    Raises
    ------
    ValueError
        ``gain`` not finite and > 0, ``weights_seed`` negative.
    """
    gain = finite("gain", gain)
    if not gain > 0.0:
        raise ValueError(f"gain must be > 0, got {gain!r}")
    if weights_seed is not None and (int(weights_seed) != weights_seed or weights_seed < 0):
        raise ValueError(f"weights_seed must be an integer >= 0 or None, got {weights_seed!r}")
    out = dict(params)
    parts = [params["everett"]] if isinstance(params["everett"], dict) else list(params["everett"])
    rng = None if weights_seed is None else np.random.default_rng(int(weights_seed))
    new_parts = []
    for part in parts:
        part = dict(part)
        if rng is not None:
            for key in ("weight", "spread", "coercivity_scale"):
                if key in part:
                    part[key] = _scaled(part[key], float(rng.uniform(1.0 - WEIGHTS_SPREAD,
                                                                     1.0 + WEIGHTS_SPREAD)))
        part["weight"] = gain * part["weight"]
        new_parts.append(part)
    out["everett"] = new_parts[0] if isinstance(params["everett"], dict) else new_parts
    out["linear_gain"] = gain * params["linear_gain"]
    if params.get("output_saturation") is not None:
        out["output_saturation"] = _scaled(params["output_saturation"], gain)
    if "offset" in params:
        out["offset"] = gain * params["offset"]
    return out


def make_transducer(name: str, fs_hz: float | None = None, noise_std: float | None = None,
                    seed: int | None = None, gain: float = 1.0,
                    weights_seed: int | None = None) -> Transducer:
    """Build a preset transducer.

    Parameters
    ----------
    name : {'sma', 'piezo'}
        Preset name (see :data:`PRESETS`).
    fs_hz : float, optional
        Sampling rate (Hz); default the preset's ``fs_hz``.
    noise_std : float, optional
        Sensor noise (output units); default the preset's ``noise_std``.
    seed : int, optional
        Noise seed.
    gain : float
        Output gain, > 0 (:func:`vary_params`); 1 = the preset.
    weights_seed : int, optional
        Seed of varied Preisach weights (:func:`vary_params`); None = the preset's.

    Returns
    -------
    Transducer
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    info = PRESETS[name]
    fs = info.fs_hz if fs_hz is None else finite("fs_hz", fs_hz)
    if fs <= 0.0:
        raise ValueError(f"fs_hz must be > 0, got {fs!r}")
    ns = info.noise_std if noise_std is None else finite("noise_std", noise_std)
    params = info.params
    if gain != 1.0 or weights_seed is not None:
        params = vary_params(params, gain, weights_seed)
    return _build(name, params, fs, ns, seed)
