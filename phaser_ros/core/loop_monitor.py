"""Online loop measures of stamped samples, one channel or many (the monitors' core).

The monitor nodes (:mod:`phaser_ros.nodes.monitor`, one input/output pair,
and :mod:`phaser_ros.nodes.multi_monitor`, one pair per channel) and the
multi-channel ``phaser-ros analyze`` share two small pieces:

* :class:`StampedLoopMeasures`: one pair's
  :class:`~phaser_ros.core.measures.LoopMeasureAccumulator` fed with samples
  stamped in integer nanoseconds (the ROS header stamps), timed in seconds
  since the first sample after a reset; a non-finite sample or one whose
  stamp is not after the previous one is refused and counted, never pushed.
  The batch equivalent is :func:`~phaser_ros.core.measures.loop_measures`
  on the accepted samples with ``t_s = (ns - ns[0]) * 1e-9``.
* :class:`ChannelInputs`: per channel, the input value *in force* at an
  output sample's stamp, when input and output are two multi-channel
  streams (setpoints and displacements): the newest input message stamped at
  or before the output's stamp. Input messages may arrive ahead of their
  stamp (a ``setpoint_stamped`` stream published ahead of time); they wait
  until an output sample reaches their stamp. A non-finite input value is
  refused for its channel (counted) and that channel's previous input stays
  in force -- the multi-channel controller's rule for a setpoint.

Both take plain floats and ints; nothing here imports ROS.

Examples
--------
>>> inputs = ChannelInputs(2)
>>> inputs.add(1_000, [1.0, float("nan")])
True
>>> inputs.add(3_000, [2.0, 5.0])
True
>>> inputs.at(2_000), inputs.nonfinite
([1.0, nan], [0, 1])
>>> inputs.at(3_000)
[2.0, 5.0]
"""

from __future__ import annotations

import bisect
import math
from typing import Optional, Sequence

from .measures import LoopMeasureAccumulator, LoopResult

__all__ = ["StampedLoopMeasures", "ChannelInputs"]


class StampedLoopMeasures:
    """One input/output pair's loop measures, fed sample by sample with ns stamps.

    Parameters
    ----------
    fs_hz : float
        Nominal sample rate, Hz: the time base without stamps (sample ``k``
        at ``k / fs_hz``), and ``max_loop_s`` in samples.
    dead_band : float, optional
        Reversal dead band, input units (>= 0).
    n_points : int, optional
        Time fractions per path for M (>= 2).
    max_loop_s : float, optional
        Discard a loop still open this long, seconds; None keeps it.
    use_stamps : bool, optional
        Time samples by their stamps (s since the first sample after a
        reset); False: by their index at ``fs_hz``, the stamps only echoed.

    Attributes
    ----------
    acc : LoopMeasureAccumulator
    accepted : int
        Samples pushed since construction (cumulative over resets).
    nonfinite : int
        Samples refused: input or output NaN or infinite.
    out_of_order : int
        Samples refused: stamp not after the previous accepted one (a clock
        step, a replay restarted); only with ``use_stamps``.

    Raises
    ------
    ValueError
        Bad ``fs_hz``, ``dead_band`` or ``n_points`` (from the accumulator).

    Examples
    --------
    >>> m = StampedLoopMeasures(1000.0)
    >>> m.push(0.0, 0.0, 5_000), m.push(float("nan"), 0.0, 6_000), m.push(1.0, 1.0, 5_000)
    ((True, None), (False, None), (False, None))
    >>> m.accepted, m.nonfinite, m.out_of_order
    (1, 1, 1)
    """

    def __init__(self, fs_hz: float, dead_band: float = 0.0, n_points: int = 100, *,
                 max_loop_s: Optional[float] = None, use_stamps: bool = True) -> None:
        self.acc = LoopMeasureAccumulator(fs_hz, dead_band=dead_band, n_points=n_points,
                                          max_loop_s=max_loop_s)
        self.use_stamps = bool(use_stamps)
        self.accepted = 0
        self.nonfinite = 0
        self.out_of_order = 0
        self._t0_ns = 0
        self._last_ns: Optional[int] = None

    @property
    def count(self) -> int:
        """Samples pushed since the last reset (the next sample's index)."""
        return self.acc.count

    def reset(self) -> None:
        """Restart the loop count: the next sample is index 0 at time 0 (counters kept)."""
        self.acc.reset()
        self._last_ns = None

    def push(self, x: float, y: float, ns: int) -> tuple[bool, Optional[LoopResult]]:
        """Add one sample; return ``(accepted, the loop it closed or None)``.

        Parameters
        ----------
        x, y : float
            Input and output sample.
        ns : int
            The sample's stamp, ns (any epoch; only differences count).
        """
        if not (math.isfinite(x) and math.isfinite(y)):
            self.nonfinite += 1
            return False, None
        t = None
        if self.use_stamps:
            if self._last_ns is None:
                self._t0_ns = ns
            elif ns <= self._last_ns:
                self.out_of_order += 1
                return False, None
            self._last_ns = ns
            t = (ns - self._t0_ns) * 1e-9  # s since the first sample after a reset
        result = self.acc.push(x, y, t)
        self.accepted += 1
        return True, result


class ChannelInputs:
    """Per channel, the input in force at a stamp (see the module docstring).

    Parameters
    ----------
    n : int
        Number of channels (>= 1).
    max_pending : int, optional
        Input messages waiting for their stamp at most (>= 1); one more is
        refused and counted in :attr:`overflow`.

    Attributes
    ----------
    current : list of float
        Per channel, the input in force after the last :meth:`at` (NaN
        before the channel's first finite input).
    nonfinite : list of int
        Per channel, non-finite input values refused.
    late : int
        Input messages refused: stamped at or before an input already in
        force (out of order).
    overflow : int
        Input messages refused: ``max_pending`` already waiting.

    Raises
    ------
    ValueError
        ``n`` < 1 or ``max_pending`` < 1.
    """

    def __init__(self, n: int, max_pending: int = 1024) -> None:
        if int(n) != n or n < 1:
            raise ValueError(f"ChannelInputs needs n >= 1 channels, got {n!r}")
        if int(max_pending) != max_pending or max_pending < 1:
            raise ValueError(f"max_pending must be an integer >= 1, got {max_pending!r}")
        self.n = int(n)
        self.max_pending = int(max_pending)
        self.current = [math.nan] * self.n
        self.nonfinite = [0] * self.n
        self.late = 0
        self.overflow = 0
        self._stamps: list[int] = []  # pending, ascending
        self._values: list[Sequence[float]] = []
        self._applied_ns: Optional[int] = None  # stamp of the newest input in force

    @property
    def pending(self) -> int:
        """Input messages waiting for an output stamp at or after theirs."""
        return len(self._stamps)

    def add(self, ns: int, values: Sequence[float]) -> bool:
        """Queue one input message (stamp ``ns``, one value per channel); False if refused.

        Raises
        ------
        ValueError
            ``values`` does not hold exactly ``n`` values (the caller refuses
            the message whole).
        """
        if len(values) != self.n:
            raise ValueError(f"input: {len(values)} values for {self.n} channels")
        if self._applied_ns is not None and ns <= self._applied_ns:
            self.late += 1
            return False
        if len(self._stamps) >= self.max_pending:
            self.overflow += 1
            return False
        i = bisect.bisect_right(self._stamps, ns)
        self._stamps.insert(i, ns)
        self._values.insert(i, values)
        return True

    def at(self, ns: int) -> list[float]:
        """Apply every pending input stamped at or before ``ns``; return :attr:`current`.

        The returned list is the live :attr:`current` (do not keep it across calls).
        """
        stamps = self._stamps
        if stamps and stamps[0] <= ns:
            k = bisect.bisect_right(stamps, ns)
            cur, bad = self.current, self.nonfinite
            for values in self._values[:k]:
                for i, v in enumerate(values):
                    v = float(v)
                    if math.isfinite(v):
                        cur[i] = v
                    else:
                        bad[i] += 1
            self._applied_ns = stamps[k - 1]
            del stamps[:k]
            del self._values[:k]
        return self.current

    def reset(self) -> None:
        """Forget the inputs in force and the pending ones (counters kept)."""
        self.current = [math.nan] * self.n
        self._stamps.clear()
        self._values.clear()
        self._applied_ns = None
