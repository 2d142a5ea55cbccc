"""Closed-loop phaser controller: ``u = sat(Φ[kff·r + R[K·(e + ωi ∫e)]])``.

The paper's loop (Fig. 7 and Fig. 9 of Cruz-Hernández & Hayward, 2001) is
``u = K · Φ[r − y]``: the phaser Φ sits *in tandem with the plant*, directly
in front of it, so that phaser and plant together look lag-free to whatever
drives them.  A loop that has to run on a real transducer needs three more
things, all of which sit *inside* the phaser's input so that the tandem
connection is kept for every path that reaches the plant:

* **feed-forward** ``kff · r``: a piezo is static below its resonance, and
  with one sample of delay a proportional loop around a static plant is
  stable only for loop gain ``K·g < 1`` -- far too little to track.  The
  feed-forward (``kff ≈ 1/g``, the inverse of the plant's in-band gain) does
  the tracking; going through the phaser it is the paper's open-loop
  compensation of Fig. 7, and the feedback corrects what is left;
* **integral action** ``K · ωi ∫ e`` (``ωi = 2π · integral_hz``) removes the
  static error that the feed-forward leaves (offsets, gain mismatch) --
  optionally leaky (``integral_leak_hz``), i.e. a lag compensator that
  raises the loop gain in band without adding much phase there -- with
  **anti-windup** by conditional integration: while the command sits at a
  limit the integrator does not integrate errors that push further into it;
* an optional **high-frequency roll-off** ``R`` (Butterworth low-pass,
  ``rolloff_hz``, order 1 or 2) on the feedback correction: a phase lead has
  gain > 1 above its band, which a loop with little plant attenuation there
  (a piezo up to its resonance) turns into chatter or instability.  ``R``
  acts on the feedback only, so the feed-forward path -- which carries most
  of the command and is smooth -- picks up none of its in-band lag; and it
  sits before Φ so that there is still a single phaser in tandem with the
  plant.

``mode='gain_only'`` is the comparator: the same loop with Φ = 1.

**Phaser on the feed-forward path** (``mode='feedforward_fixed'`` /
``'feedforward_variable'``): ``u = sat(Φ[kff·r] + R[K·e + I])``.  The
feedback path is phaser-free (its margins are ``gain_only``'s: a lead in
tandem raises the loop gain above its band, which equal margins pay for
with a weaker loop); the phaser only advances the feed-forward, which
carries the plant's lag open loop.

Timing is that of a sampled controller on hardware: at tick ``k`` the
controller reads ``r[k]`` and the measurement ``y[k]`` (the plant's response
to the command of tick ``k − 1``) and issues ``u[k]``, which the plant sees
until the next tick -- one sample of delay around the loop.
:func:`simulate_closed_loop` reproduces exactly that.

Units: the reference ``r`` and feedback ``y`` are in plant *output* units,
the command ``u`` in plant *input* units; ``loop_gain`` ``K`` and
``feedforward_gain`` ``kff`` are therefore in input units per output unit.
Frequencies in Hz, angles in degrees.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from .checks import finite, in_band, sample_rate

__all__ = [
    "MODES",
    "FEEDFORWARD_MODES",
    "MAGNITUDE_SOURCES",
    "Rolloff",
    "Notch",
    "Lag",
    "PhaserController",
    "simulate_closed_loop",
]

#: controller modes; all but ``gain_only`` need a phaser object.  The
#: ``feedforward_*`` modes put the phaser on the feed-forward path only
#: (``u = sat(Φ[kff·r] + R[K·e + I])``): the feedback loop -- and so its
#: stability margins -- is that of ``gain_only``, the phaser shapes the
#: feed-forward alone.
MODES = ("variable", "fixed", "hilbert", "pd", "gain_only", "feedforward_fixed",
         "feedforward_variable")

#: modes whose phaser sits on the feed-forward path only (see :data:`MODES`)
FEEDFORWARD_MODES = ("feedforward_fixed", "feedforward_variable")

#: what selects the variable phaser's angle: ``reference`` the set point
#: ``r`` itself (output units: the table must then be indexed by the output
#: amplitude each input amplitude produces, as :mod:`.design` does), ``input``
#: the phaser's own input ``v = kff·r + R[K·e + I]`` or ``command`` the
#: previous command ``u[k-1]`` (both plant-input units).
MAGNITUDE_SOURCES = ("input", "command", "reference")


class Rolloff:
    """Butterworth low-pass of order 1 or 2, bilinear with pre-warping.

    Parameters
    ----------
    cutoff_hz : float
        -3 dB frequency in Hz, ``0 < cutoff_hz < fs_hz / 2``.
    fs_hz : float
        Sampling rate in Hz.
    order : int
        1 or 2.

    Notes
    -----
    Unit DC gain.  Runs as one direct-form-II-transposed biquad on plain
    Python floats.  In-band phase at ``f << cutoff_hz``: about
    ``-f/cutoff_hz`` rad (order 1) or ``-sqrt(2) f/cutoff_hz`` rad (order 2).
    """

    def __init__(self, cutoff_hz: float, fs_hz: float, order: int = 2) -> None:
        fs_hz = sample_rate(fs_hz)
        cutoff_hz = in_band("rolloff cutoff_hz", cutoff_hz, fs_hz)
        if order not in (1, 2):
            raise ValueError(f"rolloff order must be 1 or 2, got {order!r}")
        self.cutoff_hz = cutoff_hz
        self.fs_hz = fs_hz
        self.order = int(order)
        c = 1.0 / math.tan(math.pi * cutoff_hz / fs_hz)  # pre-warped s = c (z-1)/(z+1)
        if order == 1:
            a0 = 1.0 + c
            self._b = (1.0 / a0, 1.0 / a0, 0.0)
            self._a = ((1.0 - c) / a0, 0.0)
        else:
            q = math.sqrt(2.0)
            a0 = c * c + q * c + 1.0
            self._b = (1.0 / a0, 2.0 / a0, 1.0 / a0)
            self._a = ((2.0 - 2.0 * c * c) / a0, (c * c - q * c + 1.0) / a0)
        self.reset()

    def reset(self, x0: float = 0.0) -> None:
        """Set the steady state for a constant input ``x0`` (output ``x0``)."""
        b0, b1, b2 = self._b
        a1, a2 = self._a
        x0 = float(x0)
        # DF2T steady state with y = x = x0
        self._s2 = (b2 - a2) * x0
        self._s1 = (b1 - a1) * x0 + self._s2

    def step(self, x: float) -> float:
        """Filter one sample."""
        b0, b1, b2 = self._b
        a1, a2 = self._a
        y = b0 * x + self._s1
        self._s1 = b1 * x - a1 * y + self._s2
        self._s2 = b2 * x - a2 * y
        return y

    def frequency_response(self, f_hz: Any) -> np.ndarray:
        """Complex response of the discrete filter at ``f_hz`` (Hz)."""
        f = np.asarray(f_hz, dtype=float)
        z = np.exp(-2j * np.pi * f / self.fs_hz)  # z^-1
        b0, b1, b2 = self._b
        a1, a2 = self._a
        return (b0 + b1 * z + b2 * z * z) / (1.0 + a1 * z + a2 * z * z)


class Notch:
    """Notch on the feedback correction: ``(s² + 2ζz ω0 s + ω0²) / (s² + 2ζp ω0 s + ω0²)``.

    Parameters
    ----------
    notch_hz : float
        Centre ``ω0 / 2π`` in Hz, ``0 < notch_hz < fs_hz / 2`` (the identified
        resonance).
    fs_hz : float
        Sampling rate in Hz.
    zero_damping : float
        ``ζz`` >= 0: the zeros' damping (that of the resonance it cancels; 0 = a
        zero of transmission at ``notch_hz``).
    pole_damping : float
        ``ζp`` > ``ζz``: the poles' damping; the depth at ``notch_hz`` is
        ``ζz / ζp`` and the width grows with ``ζp``.

    Notes
    -----
    Unit DC and high-frequency gain.  Bilinear with pre-warping at
    ``notch_hz`` (the centre is exact); one direct-form-II-transposed biquad
    on plain floats, the same interface as :class:`Rolloff`.
    """

    def __init__(self, notch_hz: float, fs_hz: float, zero_damping: float = 0.05,
                 pole_damping: float = 0.7) -> None:
        fs_hz = sample_rate(fs_hz)
        notch_hz = in_band("notch_hz", notch_hz, fs_hz)
        zero_damping = finite("zero_damping", zero_damping)
        pole_damping = finite("pole_damping", pole_damping)
        if zero_damping < 0.0:
            raise ValueError(f"notch zero_damping must be >= 0, got {zero_damping!r}")
        if not pole_damping > zero_damping:
            raise ValueError(f"notch pole_damping {pole_damping!r} must exceed zero_damping "
                             f"{zero_damping!r}")
        self.notch_hz, self.fs_hz = notch_hz, fs_hz
        self.zero_damping, self.pole_damping = zero_damping, pole_damping
        w0 = 2.0 * math.pi * notch_hz
        c = w0 / math.tan(w0 / (2.0 * fs_hz))  # s = c (1 - z^-1) / (1 + z^-1), pre-warped
        def quad(zeta):
            return (c * c + 2 * zeta * w0 * c + w0 * w0, 2 * (w0 * w0 - c * c),
                    c * c - 2 * zeta * w0 * c + w0 * w0)
        b, a = quad(zero_damping), quad(pole_damping)
        self._b = (b[0] / a[0], b[1] / a[0], b[2] / a[0])
        self._a = (a[1] / a[0], a[2] / a[0])
        self.reset()

    reset = Rolloff.reset
    step = Rolloff.step
    frequency_response = Rolloff.frequency_response


class Lag:
    """Lag compensator on the feedback correction: ``(1/β) (s + ωz) / (s + ωz/β)``.

    Unit DC gain, high-frequency gain ``1/β``: with the loop gain raised by
    ``β`` it multiplies the low-frequency loop gain by up to ``β`` (below
    ``lag_hz / β``) and leaves the crossover alone when ``lag_hz`` is well below
    it -- more rejection at the operating frequencies for a few degrees of
    phase margin.

    Parameters
    ----------
    lag_hz : float
        Zero ``ωz / 2π`` (Hz), ``0 < lag_hz < fs_hz / 2``; the pole is at ``lag_hz / ratio``.
    fs_hz : float
        Sampling rate in Hz.
    ratio : float
        ``β`` > 1, the low-frequency boost.

    Notes
    -----
    Bilinear with pre-warping at ``lag_hz``; runs as :class:`Rolloff` does.
    """

    def __init__(self, lag_hz: float, fs_hz: float, ratio: float) -> None:
        fs_hz = sample_rate(fs_hz)
        lag_hz = in_band("lag_hz", lag_hz, fs_hz)
        ratio = finite("lag_ratio", ratio)
        if not ratio > 1.0:
            raise ValueError(f"lag_ratio must be > 1, got {ratio!r}")
        self.lag_hz, self.fs_hz, self.ratio = lag_hz, fs_hz, ratio
        wz = 2.0 * math.pi * lag_hz
        wp = wz / ratio
        c = wz / math.tan(wz / (2.0 * fs_hz))
        d = ratio * (c + wp)
        self._b = ((c + wz) / d, (wz - c) / d, 0.0)
        self._a = ((wp - c) / (c + wp), 0.0)
        self.reset()

    reset = Rolloff.reset
    step = Rolloff.step
    frequency_response = Rolloff.frequency_response


def _phaser_dc_gain(phaser: Any, magnitude: float | None = None) -> float:
    """DC gain of a streaming phaser (1.0 when it cannot be evaluated).

    A variable phaser is evaluated at ``magnitude`` (default: its current
    magnitude estimate).
    """
    try:
        if hasattr(phaser, "magnitude"):  # variable phaser: at the given magnitude
            a = float(phaser.magnitude) if magnitude is None else float(magnitude)
            sos_at = getattr(phaser, "sos_at", None)
            if sos_at is not None:  # exact DC gain of the streaming sections
                g = 1.0
                for b0, b1, b2, _a0, a1, a2 in np.asarray(sos_at(a)).tolist():
                    g *= (b0 + b1 + b2) / (1.0 + a1 + a2)
                return g if math.isfinite(g) and abs(g) > 1e-12 else 1.0
            h = complex(np.asarray(phaser.frequency_response(np.array([0.0]), a))[0])
        else:
            h = complex(np.asarray(phaser.frequency_response(np.array([0.0])))[0])
    except Exception:  # noqa: BLE001 - any phaser without a DC response
        return 1.0
    g = h.real
    return g if math.isfinite(g) and abs(g) > 1e-12 else 1.0


def _streaming_dc_gain(phaser: Any, magnitude: float = 0.0) -> float:
    """DC gain of the streaming phaser as it computes it: its steady state for input 1.

    Resets the phaser (the caller resets it again).  Exact to rounding for the
    filter as it runs, which the analytic response is not for poles close to
    ``z = 1``; falls back to :func:`_phaser_dc_gain`.
    """
    try:
        if hasattr(phaser, "magnitude"):
            phaser.reset(1.0, magnitude)
            g = float(phaser.step(1.0, magnitude))
        else:
            phaser.reset(1.0)
            g = float(phaser.step(1.0))
    except Exception:  # noqa: BLE001 - a phaser without streaming steady state
        return _phaser_dc_gain(phaser, magnitude if hasattr(phaser, "magnitude") else None)
    return g if math.isfinite(g) and abs(g) > 1e-12 else _phaser_dc_gain(phaser)


class PhaserController:
    """Sampled phaser controller ``u = sat(Φ[kff·r + R[K·e + I]])``.

    Parameters
    ----------
    phaser : Phaser or VariablePhaser or None
        The streaming phaser Φ (``step(x)``, or ``step(x, magnitude_signal)``
        for ``mode='variable'``).  Ignored (may be None) for ``gain_only``.
    loop_gain : float
        Proportional gain ``K`` >= 0, command units per output unit.
    fs_hz : float
        Controller rate in Hz; must equal the phaser's ``fs_hz``.
    integral_hz : float, optional
        PI corner ``fi`` in Hz: the integral term is ``K · 2π fi ∫ e dt``.
        0 (default) disables integral action.
    feedforward_gain : float, optional
        ``kff``, command units per output unit (typically ``1/g`` with ``g``
        the plant's in-band gain).  Default 0.
    command_limits : (float, float), optional
        ``(lo, hi)`` of the actuator driver, ``lo < hi``; the command is
        saturated there (this is the driver's limit, reported by
        :attr:`saturated`, not a silent clamp).  Default ``(-inf, inf)``.
    rolloff_hz : float or None, optional
        Cut-off of the low-pass ``R`` on the feedback correction, in Hz;
        None: no roll-off.
    rolloff_order : int, optional
        1 or 2 (default 2).
    mode : str, optional
        One of :data:`MODES`; default ``'variable'``.  ``feedforward_fixed``
        and ``feedforward_variable`` take a fixed / variable phaser and run it
        on the feed-forward ``kff·r`` only.
    magnitude_source : str, optional
        One of :data:`MAGNITUDE_SOURCES` (variable mode only); default
        ``'reference'``.
    anti_windup : bool, optional
        Conditional integration while saturated (default True).
    notch : Notch or None, optional
        A notch after the roll-off on the feedback correction (at an
        identified resonance); None: none.
    lag : Lag or None, optional
        A lag compensator after the notch (unit DC gain, more low-frequency
        loop gain); None: none.
    integral_leak_hz : float, optional
        Leak ``fl`` of the integrator in Hz: the PI part becomes
        ``K (1 + 2π fi / (s + 2π fl))``, a lag compensator with DC gain
        ``K (1 + fi/fl)`` whose phase stays small above ``fl``.  0 (default):
        pure integrator.  With a leak the reset is bumpless for the first
        step only (the integrator then decays with time constant
        ``1 / (2π fl)``).

    Notes
    -----
    With ``kff = 0``, ``integral_hz = 0`` and no roll-off this is exactly the
    paper's ``u = K · Φ[r − y]``.  Everything that reaches the plant passes
    the phaser, so the plant's lag is compensated for the feed-forward and the
    feedback alike.  :meth:`step` uses plain floats only.
    """

    def __init__(
        self,
        phaser: Any,
        loop_gain: float,
        fs_hz: float,
        integral_hz: float = 0.0,
        feedforward_gain: float = 0.0,
        command_limits: tuple[float, float] = (-math.inf, math.inf),
        rolloff_hz: float | None = None,
        mode: str = "variable",
        rolloff_order: int = 2,
        magnitude_source: str = "reference",
        anti_windup: bool = True,
        integral_leak_hz: float = 0.0,
        notch: "Notch | None" = None,
        lag: "Lag | None" = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if magnitude_source not in MAGNITUDE_SOURCES:
            raise ValueError(
                f"magnitude_source must be one of {MAGNITUDE_SOURCES}, got {magnitude_source!r}")
        fs_hz = finite("fs_hz", fs_hz)
        if fs_hz <= 0:
            raise ValueError(f"fs_hz must be > 0, got {fs_hz!r}")
        loop_gain = finite("loop_gain", loop_gain)
        if loop_gain < 0:
            raise ValueError(f"loop_gain must be >= 0, got {loop_gain!r}")
        integral_hz = finite("integral_hz", integral_hz)
        if integral_hz < 0 or integral_hz >= fs_hz / 2:
            raise ValueError(f"integral_hz must lie in [0, fs/2), got {integral_hz!r}")
        feedforward_gain = finite("feedforward_gain", feedforward_gain)
        lo, hi = (float(command_limits[0]), float(command_limits[1]))
        if math.isnan(lo) or math.isnan(hi) or not lo < hi:
            raise ValueError(f"command_limits must satisfy lo < hi, got {command_limits!r}")
        self._ff_path = mode in FEEDFORWARD_MODES
        base = mode[len("feedforward_"):] if self._ff_path else mode
        if mode != "gain_only":
            if phaser is None:
                raise ValueError(f"mode {mode!r} needs a phaser, got None")
            pfs = getattr(phaser, "fs_hz", fs_hz)
            if abs(float(pfs) - fs_hz) > 1e-9 * fs_hz:
                raise ValueError(
                    f"phaser fs_hz {pfs!r} differs from the controller's fs_hz {fs_hz!r}")
            if base == "variable" and not hasattr(phaser, "magnitude"):
                raise ValueError(f"mode {mode!r} needs a VariablePhaser "
                                 f"(step(x, magnitude_signal)), got {type(phaser).__name__}")
        self.phaser = phaser if mode != "gain_only" else None
        self.mode = mode
        self.fs_hz = fs_hz
        self.loop_gain = loop_gain
        self.integral_hz = integral_hz
        integral_leak_hz = finite("integral_leak_hz", integral_leak_hz)
        if integral_leak_hz < 0 or integral_leak_hz >= fs_hz / 2:
            raise ValueError(f"integral_leak_hz must lie in [0, fs/2), got {integral_leak_hz!r}")
        self.integral_leak_hz = integral_leak_hz
        # leaky integrator I[k+1] = a I[k] + K ωi/fs e[k]; a = 1 for a pure integrator
        self._leak = math.exp(-2.0 * math.pi * integral_leak_hz / fs_hz)
        self.feedforward_gain = feedforward_gain
        self.command_limits = (lo, hi)
        self.magnitude_source = magnitude_source
        self.anti_windup = bool(anti_windup)
        self.rolloff = None if rolloff_hz is None else Rolloff(rolloff_hz, fs_hz, rolloff_order)
        self.rolloff_hz = None if rolloff_hz is None else float(rolloff_hz)
        if notch is not None and not isinstance(notch, Notch):
            raise ValueError(f"notch must be a Notch or None, got {notch!r}")
        if notch is not None and abs(notch.fs_hz - fs_hz) > 1e-9 * fs_hz:
            raise ValueError(f"notch fs_hz {notch.fs_hz!r} differs from the controller's {fs_hz!r}")
        self.notch = notch
        if lag is not None and not isinstance(lag, Lag):
            raise ValueError(f"lag must be a Lag or None, got {lag!r}")
        if lag is not None and abs(lag.fs_hz - fs_hz) > 1e-9 * fs_hz:
            raise ValueError(f"lag fs_hz {lag.fs_hz!r} differs from the controller's {fs_hz!r}")
        self.lag = lag
        # integral increment per unit error per sample (Tustin-free forward Euler)
        self._ki_dt = loop_gain * 2.0 * math.pi * integral_hz / fs_hz
        self._variable = base == "variable"
        self._dc = 1.0 if self.phaser is None else _phaser_dc_gain(self.phaser)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self, feedback: float = 0.0, command: float = 0.0,
              magnitude: float | None = None) -> None:
        """Bumpless reset: with ``reference == feedback`` the next command is ``command``.

        Exact (to rounding) with integral action, in every mode: the
        integrator absorbs the difference between ``command`` and what the
        feed-forward alone would give, the phaser and the roll-off are set to
        the steady state of the constant input ``v0`` that produces
        ``command`` (``v0 = command / Φ(0)``), and with a leaky integrator the
        integrator is pre-scaled so that it holds the right value *after* the
        first step's leak (with a leak the command then decays with time
        constant ``1 / (2π fl)``, as the loop would).  Without integral action
        no state can hold an arbitrary command at zero error: the filters are
        set to the steady state of ``kff·feedback`` and the next command is
        ``Φ(0)·kff·feedback``.

        In ``variable`` mode ``Φ(0)`` and the phaser's steady state are those
        at the magnitude the next step will schedule on: ``magnitude`` if
        given, else what :attr:`magnitude_source` gives when
        ``reference == feedback`` (``|feedback|`` for ``reference``,
        ``|command|`` for ``command``, ``|v0|`` for ``input``).  The magnitude
        estimator is then primed on the next :meth:`step` with that tick's
        magnitude signal: the loop estimator holds ``|m|`` of the first tick
        until it has seen two reversals (exact for the set points of
        :mod:`phaser_ros.core.signals`, which start at a reversal), instead
        of 0.

        Parameters
        ----------
        feedback : float
            Current plant output (output units).
        command : float
            Command currently applied to the plant (input units).
        magnitude : float or None, optional
            Variable mode only: magnitude signal of the next step (units of
            :attr:`magnitude_source`); default as described above.
        """
        feedback = finite("feedback", feedback)
        command = finite("command", command)
        if magnitude is not None:
            magnitude = finite("magnitude", magnitude)
        kff_y = self.feedforward_gain * feedback
        integ = self._ki_dt > 0.0
        m0 = 0.0
        if self._variable:
            src = self.magnitude_source
            if magnitude is not None:
                m0 = magnitude
            elif src == "reference":
                m0 = feedback
            elif src == "command":
                m0 = command
            elif self._ff_path:  # 'input': the phaser's input is kff·r
                m0 = kff_y
            elif integ:  # 'input': v0 = command / dc(|v0|), a fixed point
                m0 = command
                for _ in range(20):
                    nxt = command / _streaming_dc_gain(self.phaser, abs(m0))
                    if abs(nxt - m0) <= 1e-13 * max(1.0, abs(nxt)):
                        m0 = nxt
                        break
                    m0 = nxt
            else:
                m0 = kff_y
        if self.phaser is not None:
            self._dc = _streaming_dc_gain(self.phaser, abs(m0))
        # steady state: Φ (DC gain dc) and R (DC gain 1) at constant input v0;
        # only the integrator can hold an arbitrary command at zero error.
        if self._ff_path:  # Φ at the steady state of kff·y, the feedback holds the rest
            v0 = kff_y
            held = command - self._dc * kff_y if integ else 0.0
            self._integral = held / self._leak if integ else 0.0
        elif integ:
            v0 = command / self._dc
            held = v0 - kff_y  # integrator value after the first step (e = 0)
            self._integral = held / self._leak
        else:
            v0 = kff_y
            held = 0.0
            self._integral = 0.0
        if self.phaser is not None:
            if self._variable:
                try:
                    self.phaser.reset(v0, m0)
                except TypeError:
                    self.phaser.reset(v0)
            else:
                try:
                    self.phaser.reset(v0)
                except TypeError:
                    self.phaser.reset()
        if self.rolloff is not None:
            self.rolloff.reset(held)
        if self.notch is not None:
            self.notch.reset(held)
        if self.lag is not None:
            self.lag.reset(held)
        self._last_u = command
        self._sat = 0  # -1 low, +1 high
        # prime the variable phaser's magnitude estimator with the first sample
        # of its scheduling signal (see step); signals that start at a
        # reversal (phaser_ros.core.signals) then schedule right from the start
        self._prime = self._variable
        self.last_input = v0

    @property
    def saturated(self) -> bool:
        """True when the last command sat at one of ``command_limits``."""
        return self._sat != 0

    @property
    def angle_deg(self) -> float:
        """Current phaser angle in degrees (0 for ``gain_only``)."""
        return 0.0 if self.phaser is None else float(self.phaser.angle_deg)

    @property
    def magnitude(self) -> float:
        """Current magnitude estimate of the variable phaser (NaN otherwise)."""
        if self._variable:
            return float(self.phaser.magnitude)
        return math.nan

    @property
    def integral(self) -> float:
        """Current integrator state (command units, before the phaser)."""
        return self._integral

    # --------------------------------------------------------------- hot path
    def step(self, reference: float, feedback: float, feedforward: float | None = None,
             magnitude: float | None = None) -> float:
        """One controller tick; return the command ``u`` (input units).

        Parameters
        ----------
        reference, feedback : float
            ``r[k]`` and ``y[k]`` in output units.
        feedforward : float or None
            If given, an already-phased feed-forward command added after the
            phaser instead of ``kff·r`` before it (used to put the non-causal
            ideal phaser, applied offline to the known reference, in the loop;
            see :mod:`phaser_ros.apps.reproduce`).
        magnitude : float or None
            If given, overrides the variable phaser's magnitude signal.
        """
        if not (math.isfinite(reference) and math.isfinite(feedback)):
            raise ValueError(f"reference and feedback must be finite, got "
                             f"{reference!r}, {feedback!r}")
        e = reference - feedback
        if self._ki_dt > 0.0:
            pushing = (self._sat > 0 and e > 0.0) or (self._sat < 0 and e < 0.0)
            if not (self.anti_windup and pushing):
                self._integral = self._leak * self._integral + self._ki_dt * e
        fb = self.loop_gain * e + self._integral
        if self.rolloff is not None:
            fb = self.rolloff.step(fb)
        if self.notch is not None:
            fb = self.notch.step(fb)
        if self.lag is not None:
            fb = self.lag.step(fb)
        if feedforward is None:
            v = self.feedforward_gain * reference + fb
            post = 0.0
        else:
            v = fb
            post = float(feedforward)
        phaser = self.phaser
        if self._ff_path:
            # the phaser on the feed-forward only: Φ[kff·r] + fb (an explicit
            # feed-forward replaces the phased one)
            if feedforward is None:
                v = self.feedforward_gain * reference
                post = fb
            else:
                phaser = None
                v = fb
        self.last_input = v
        if phaser is None:
            w = v
        elif self._variable:
            if magnitude is None:
                src = self.magnitude_source
                m = reference if src == "reference" else (v if src == "input" else self._last_u)
            else:
                m = magnitude
            if self._prime:
                self._prime = False
                est = getattr(phaser, "estimator", None)
                if est is not None:
                    est.reset(m)
            w = phaser.step(v, m)
        else:
            w = phaser.step(v)
        w += post
        lo, hi = self.command_limits
        if w > hi:
            u, self._sat = hi, 1
        elif w < lo:
            u, self._sat = lo, -1
        else:
            u, self._sat = w, 0
        self._last_u = u
        return u

    # ------------------------------------------------------------ linear view
    def frequency_response(self, f_hz: Any, magnitude: float | None = None) -> np.ndarray:
        """Complex response ``u/e`` of the feedback path (no saturation), per Hz.

        ``K (1 + fi/(j f)) R(f) Φ(f)``, the integrator in its discrete
        forward-Euler form (no Φ for the ``feedforward_*`` modes: their
        phaser is outside the loop).  For a variable phaser ``magnitude``
        selects the angle (required).
        """
        f = np.asarray(f_hz, dtype=float)
        zinv = np.exp(-2j * np.pi * f / self.fs_hz)
        with np.errstate(divide="ignore", invalid="ignore"):
            integ = self._ki_dt / (1.0 - self._leak * zinv) if self._ki_dt > 0 else 0.0
        c = self.loop_gain + integ
        if self.phaser is not None and not self._ff_path:
            if self._variable:
                if magnitude is None:
                    raise ValueError("a variable phaser's response needs a magnitude")
                c = c * np.asarray(self.phaser.frequency_response(f, magnitude))
            else:
                c = c * np.asarray(self.phaser.frequency_response(f))
        if self.rolloff is not None:
            c = c * self.rolloff.frequency_response(f)
        if self.notch is not None:
            c = c * self.notch.frequency_response(f)
        if self.lag is not None:
            c = c * self.lag.frequency_response(f)
        return c


def simulate_closed_loop(
    controller: PhaserController,
    plant: Any,
    reference: Any,
    feedforward: Any = None,
    magnitude: Any = None,
    initial_command: float = 0.0,
    record: bool = False,
) -> dict[str, np.ndarray]:
    """Run the sampled loop offline with one sample of delay, as on hardware.

    At tick ``k`` the controller reads ``r[k]`` and ``y[k]`` and issues
    ``u[k]``; the plant then advances one sample under ``u[k]`` and returns
    ``y[k+1]``.  ``y[0]`` is the plant's output under ``initial_command``.
    Both plant and controller are reset (bumplessly) first.

    Parameters
    ----------
    controller : PhaserController
    plant : object
        With ``reset()`` and ``step(u) -> y`` (e.g. a ``Transducer``), run at
        the controller's rate.
    reference : array_like
        ``r[k]``, output units; finite.
    feedforward : array_like or None
        Optional already-phased feed-forward command per tick
        (see :meth:`PhaserController.step`).
    magnitude : array_like or None
        Optional magnitude signal per tick overriding the variable phaser's.
    initial_command : float
        Command applied before the first tick.
    record : bool
        Also return ``angle_deg`` and ``magnitude`` traces (variable mode).

    Returns
    -------
    dict
        ``t`` (s), ``r``, ``y`` (output units), ``u`` (input units),
        ``e = r - y``, ``saturated`` (bool), and with ``record`` the
        ``angle_deg`` and ``magnitude`` traces.
    """
    r = np.asarray(reference, dtype=float)
    if r.ndim != 1 or r.size == 0:
        raise ValueError(f"reference must be a non-empty 1-D array, got shape {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("reference contains NaN or inf samples")
    n = r.size
    ff = None if feedforward is None else np.asarray(feedforward, dtype=float)
    mg = None if magnitude is None else np.asarray(magnitude, dtype=float)
    for name, arr in (("feedforward", ff), ("magnitude", mg)):
        if arr is not None and arr.shape != r.shape:
            raise ValueError(f"{name} must have the reference's shape {r.shape}, got {arr.shape}")
        if arr is not None and not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or inf samples")
    pfs = getattr(plant, "fs_hz", controller.fs_hz)
    if abs(float(pfs) - controller.fs_hz) > 1e-9 * controller.fs_hz:
        raise ValueError(f"plant fs_hz {pfs!r} differs from the controller's {controller.fs_hz!r}")
    plant.reset()
    y_k = float(plant.step(float(initial_command)))
    controller.reset(feedback=y_k, command=float(initial_command))
    u = np.empty(n)
    y = np.empty(n)
    sat = np.zeros(n, dtype=bool)
    ang = np.empty(n) if record else None
    mag = np.empty(n) if record else None
    rl = r.tolist()
    ffl = None if ff is None else ff.tolist()
    mgl = None if mg is None else mg.tolist()
    cstep: Callable[..., float] = controller.step
    pstep = plant.step
    for k in range(n):
        y[k] = y_k
        if ffl is None and mgl is None:
            u_k = cstep(rl[k], y_k)
        else:
            u_k = cstep(rl[k], y_k,
                        None if ffl is None else ffl[k],
                        None if mgl is None else mgl[k])
        u[k] = u_k
        sat[k] = controller._sat != 0
        if record:
            ang[k] = controller.angle_deg
            mag[k] = controller.magnitude
        y_k = float(pstep(u_k))
    out = {"t": np.arange(n) / controller.fs_hz, "r": r, "y": y, "u": u, "e": r - y,
           "saturated": sat}
    if record:
        out["angle_deg"] = ang
        out["magnitude"] = mag
    return out
