"""Supervisory logic of the closed loop: which command goes out each cycle, and why.

:class:`LoopSupervisor` decides, once per cycle, between the controller's
output and a held or safe command, from the cycle's start time, the latest
accepted reference with its arrival time and the latest feedback with its
arrival time. It has no clock of its own: every time is an argument (the
caller's clock -- the controller node's loop clock, a benchmark's, a test's
synthetic one), so each case is reproducible offline.

Rules, in order of precedence (all times in seconds)
----------------------------------------------------
1. **Self-stall**: the cycle starts more than ``displacement_timeout_s``
   after the previous one -- the loop itself was frozen (scheduler, a
   middleware wait), so the feedback's age says nothing yet: hold the command
   in force for this cycle (counted in :attr:`self_stalls`).
2. **Stale feedback**: feedback older than ``displacement_timeout_s``
   (:attr:`stale_events`, :attr:`stale_cycles`): the loop is open. For the
   first ``stale_hold_s`` of it the command in force is *held* -- the usual
   cause is a stalled actuator or sensor process (scheduler, middleware),
   and one that resumes within that grace finds the command it last applied,
   not a jump to ``safe_command`` and back; older than ``displacement_timeout_s
   + stale_hold_s`` (a dead actuator; also before any feedback):
   ``safe_command`` (:attr:`stale_safe_events`). When fresh feedback returns,
   the controller is re-initialized from it and the command in force
   (``reset(y, u)``) and the loop resumes bumplessly (if enabled; else it
   holds); the episode (a :class:`StaleEpisode`: its length, whether it went
   safe, the resume point and the first command) is appended to
   :attr:`stale_ended` for the caller to report.
3. **Stale reference**: with ``reference_timeout_s`` > 0, no accepted
   reference for longer than that (counted from ``t_start`` until the first
   one): ``reference_action`` ``'hold'`` holds the command, ``'safe'``
   commands ``safe_command``; the loop counts as open
   (:attr:`closed` false). A fresh reference closes it bumplessly.
4. **Disabled**: hold the command in force (open loop).
5. **Closed loop**: ``controller.step(r, y)``; after a swap, a reset request
   or an enable, first ``controller.reset(y, u)`` (bumpless).

The controller is any object with ``reset(y, u)``, ``step(r, y) -> u`` and
a ``saturated`` attribute (:class:`phaser_ros.core.control.PhaserController`).
Requests from another thread (:meth:`enable`, :meth:`request_reset`,
:meth:`swap`, :meth:`configure`) are plain attribute writes that the next
:meth:`cycle` picks up.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import bisect

__all__ = ["LoopSupervisor", "MissingCommandEstimator", "REFERENCE_ACTIONS",
           "ScheduledReference", "StaleEpisode", "extrapolate_missing_sample",
           "command_for_tick", "reference_instant_ns"]

#: what a reference timeout does: hold the command in force, or command safe_command
REFERENCE_ACTIONS = ("hold", "safe")


class StaleEpisode(NamedTuple):
    """A stale-feedback episode that ended: fresh feedback came back.

    ``length_s`` its length (s); ``went_safe`` whether it outlasted the hold
    (the safe command was commanded); ``initial`` the start-up one (before
    any feedback). The resume point: ``feedback``, ``command`` (the command in
    force, input units), ``reference``, from which the controller was
    re-initialized (``reset(feedback, command)``), and ``resumed_command``,
    the first command after it (``step(reference, feedback)``; the held
    command if the loop is disabled) -- enough to check offline that the
    resumption was bumpless.
    """

    length_s: float
    went_safe: bool
    initial: bool
    feedback: float
    command: float
    reference: float
    resumed_command: float


class LoopSupervisor:
    """Choose each cycle's command (see the module docstring for the rules).

    Parameters
    ----------
    controller : object
        ``reset(y, u)``, ``step(r, y) -> u``, ``saturated``.
    safe_command : float
        Command for stale feedback (and a ``'safe'`` reference timeout), input units.
        It is also the command in force at start.
    displacement_timeout_s : float
        Feedback older than this is stale; a cycle gap longer than this is a self-stall (s), > 0.
    t_start : float
        Start time (s, the caller's clock): the reference age counts from it
        until the first reference arrives.
    reference_timeout_s : float
        0 = never; else the reference is stale after this long (s).
    reference_action : {'hold', 'safe'}
        What a stale reference does.
    stale_hold_s : float
        Hold the command this long (s, >= 0) after the feedback went stale
        before commanding ``safe_command``; 0 = safe at once.
    enabled : bool
        Start with the loop closed (True) or open, holding (False).

    Raises
    ------
    ValueError
        A non-finite or non-positive timeout, a negative reference timeout, an
        unknown action, a non-finite safe command.
    """

    def __init__(self, controller, *, safe_command: float, displacement_timeout_s: float,
                 t_start: float, reference_timeout_s: float = 0.0,
                 reference_action: str = "hold", enabled: bool = True,
                 stale_hold_s: float = 0.0) -> None:
        self.configure(safe_command=safe_command, displacement_timeout_s=displacement_timeout_s,
                       reference_timeout_s=reference_timeout_s,
                       reference_action=reference_action, stale_hold_s=stale_hold_s)
        if not math.isfinite(t_start):
            raise ValueError(f"t_start must be finite, got {t_start!r}")
        self.controller = controller
        self.enabled = bool(enabled)
        self.command = self.safe_command  # in force at start: stale feedback -> safe
        self.stale = True
        self.reference_stale = False
        self.t_start = float(t_start)
        self._t_prev = math.nan
        #: start-to-start gap of the last cycle (s); NaN before the second cycle
        self.gap_s = math.nan
        self._resync = True
        self._pending = None
        self._reset_requested = False
        self.self_stalls = 0
        self.stale_events = 0
        self.stale_cycles = 0
        self.stale_safe_events = 0  # stale episodes that outlasted the hold: safe command
        self._stale_t0 = self.t_start
        self._stale_safe = True  # at start: the safe command is in force
        self._stale_initial = True
        #: ended stale-feedback episodes (:class:`StaleEpisode`), oldest first;
        #: appended by :meth:`cycle`, popped by the caller (deque: thread-safe ends)
        self.stale_ended: deque[StaleEpisode] = deque(maxlen=256)
        self.reference_timeouts = 0
        self.reference_stale_cycles = 0
        self.saturated_cycles = 0
        self.swaps = 0

    # ------------------------------------------------------------- requests
    def configure(self, *, safe_command: float, displacement_timeout_s: float,
                  reference_timeout_s: float, reference_action: str,
                  stale_hold_s: float = 0.0) -> None:
        """Set the supervisory parameters (validated; effective at the next cycle)."""
        if not math.isfinite(safe_command):
            raise ValueError(f"safe_command must be finite, got {safe_command!r}")
        if not (math.isfinite(displacement_timeout_s) and displacement_timeout_s > 0):
            raise ValueError(f"displacement_timeout_s must be finite and > 0, got "
                             f"{displacement_timeout_s!r}")
        if not (math.isfinite(reference_timeout_s) and reference_timeout_s >= 0):
            raise ValueError(f"reference_timeout_s must be finite and >= 0, got "
                             f"{reference_timeout_s!r}")
        if not (math.isfinite(stale_hold_s) and stale_hold_s >= 0):
            raise ValueError(f"stale_hold_s must be finite and >= 0, got {stale_hold_s!r}")
        if reference_action not in REFERENCE_ACTIONS:
            raise ValueError(f"reference_action must be one of {REFERENCE_ACTIONS}, got "
                             f"{reference_action!r}")
        self.safe_command = float(safe_command)
        self.displacement_timeout_s = float(displacement_timeout_s)
        self.reference_timeout_s = float(reference_timeout_s)
        self.reference_action = reference_action
        self.stale_hold_s = float(stale_hold_s)

    def enable(self, on: bool) -> str:
        """Close (bumpless from the held command) or open (hold) the loop; return what happened."""
        if on and not self.enabled:
            self._resync = True
            self.enabled = True
            return "loop closed (bumpless from the held command)"
        if not on and self.enabled:
            self.enabled = False
            return "loop opened: command held at its last value"
        return "already " + ("enabled" if on else "disabled")

    def request_reset(self) -> None:
        """Re-initialize the controller from the feedback and the command at the next cycle."""
        self._reset_requested = True

    def swap(self, controller) -> None:
        """Use ``controller`` from the next cycle on, bumplessly."""
        self._pending = controller

    def resume_cycles(self) -> None:
        """The caller resumes calling :meth:`cycle` after a pause of its own choosing (a
        managed node back to active): the gap since the last cycle is not a stall."""
        self._t_prev = math.nan

    @property
    def closed(self) -> bool:
        """The loop is closed: enabled and the reference not stale."""
        return self.enabled and not self.reference_stale

    # ------------------------------------------------------------ the cycle
    def cycle(self, t: float, r: float, r_t: float, y: float, y_t: float) -> float:
        """The command for the cycle starting at ``t``.

        Parameters
        ----------
        t : float
            Start of this cycle (s).
        r, r_t : float
            Latest accepted reference (output units) and its arrival time (s);
            ``r_t`` = -inf if none yet.
        y, y_t : float
            Latest feedback (output units) and its arrival time (s); -inf if none yet.

        Returns
        -------
        float
            The command (input units), also kept in :attr:`command`.
        """
        ctrl = self.controller
        pending = self._pending
        if pending is not None:
            self._pending = None
            ctrl = self.controller = pending
            self.swaps += 1
            self._resync = True
        if self._reset_requested:
            self._reset_requested = False
            self._resync = True
        timeout = self.displacement_timeout_s
        gap = self.gap_s = t - self._t_prev
        self._t_prev = t
        u = self.command
        age = t - y_t
        if gap > timeout:
            self.self_stalls += 1  # hold: the inputs have not been looked at since
        elif age > timeout:
            if not self.stale:
                self.stale = True
                self.stale_events += 1
                self._stale_t0 = t
                self._stale_safe = False
                self._stale_initial = False
            self.stale_cycles += 1
            if age > timeout + self.stale_hold_s:  # dead, not stalled: safe
                if not self._stale_safe:
                    self._stale_safe = True
                    self.stale_safe_events += 1
                u = self.safe_command
            # else: hold the command in force (a stalled actuator resumes without a kick)
        elif self.stale:
            self.stale = False
            held = u
            ctrl.reset(y, u)  # resume bumplessly from the command in force
            self._resync = False
            if self.enabled:
                u = ctrl.step(r, y)
            self.stale_ended.append(StaleEpisode(t - self._stale_t0, self._stale_safe,
                                                 self._stale_initial, y, held, r, u))
        elif 0.0 < self.reference_timeout_s < t - max(r_t, self.t_start):
            if not self.reference_stale:
                self.reference_stale = True
                self.reference_timeouts += 1
            self.reference_stale_cycles += 1
            if self.reference_action == "safe":
                u = self.safe_command
        elif self.reference_stale:
            self.reference_stale = False  # a fresh reference: close the loop bumplessly
            if self.enabled:
                ctrl.reset(y, u)
                self._resync = False
                u = ctrl.step(r, y)
            else:
                self._resync = True
        elif self.enabled:
            if self._resync:
                self._resync = False
                ctrl.reset(y, u)
            u = ctrl.step(r, y)
            if ctrl.saturated:
                self.saturated_cycles += 1
        self.command = u
        return u


def extrapolate_missing_sample(y1: float, ns1: int, y0: float, ns0: int, boundary_ns: int,
                               period_ns: int) -> float | None:
    """Estimate of the sample of the period starting at ``boundary_ns``, which did not arrive.

    The last two samples ``(y0, ns0)``, ``(y1, ns1)`` (values, stamps in ns)
    extrapolated one period, ``y1 + (y1 - y0)``, if they are the two periods
    just before: ``ns1`` in ``[boundary_ns - period_ns, boundary_ns)`` and
    ``ns1 - ns0`` within half a period of ``period_ns``. Otherwise None (the
    caller runs on ``y1``): never more than one period ahead of a real sample.
    Running a cycle on the one-period-old ``y1`` instead errs by the signal's
    change over a period, which a high loop gain turns into a command kick.

    Raises
    ------
    ValueError
        A non-positive ``period_ns``.
    """
    if period_ns <= 0:
        raise ValueError(f"period_ns must be > 0, got {period_ns!r}")
    if not (boundary_ns - period_ns <= ns1 < boundary_ns):
        return None
    if ns0 <= 0 or abs((ns1 - ns0) - period_ns) >= period_ns / 2:
        return None
    return y1 + (y1 - y0)


def reference_instant_ns(deadline_ns: int, boundary_ns: int, feedback_ns: int, period_ns: int,
                         max_periods: int = 3) -> int:
    """The instant (ns) whose reference sample a cycle pairs with its feedback.

    A cycle due at ``deadline_ns`` (its period starting at ``boundary_ns``)
    normally runs on this period's feedback sample and this instant's
    reference. A cycle that runs a period or more late (its thread woke late,
    a caught-up cycle) finds a later period's sample, stamped ``feedback_ns``
    at or after ``boundary_ns + period_ns``: its error must then be that
    later instant's, so its reference is taken that many periods on too.
    Paired with its own instant's reference instead, the error is off by the
    reference's change over those periods -- one sample's error step that a
    high loop gain turns into a command kick, and a spike in the recorded
    error (r - y) that the timing budget counts as ringing. At most
    ``max_periods`` on (a sample stamped further ahead is a clock between hosts,
    not a late cycle: no shift). All times on one clock (ns).

    Raises
    ------
    ValueError
        A non-positive ``period_ns``.
    """
    if period_ns <= 0:
        raise ValueError(f"period_ns must be > 0, got {period_ns!r}")
    periods = (feedback_ns - boundary_ns) // period_ns
    if 1 <= periods <= max_periods:
        return deadline_ns + periods * period_ns
    return deadline_ns


class ScheduledReference:
    """Reference samples stamped with the time they apply at, taken when due.

    A setpoint stream published ahead of time (each sample stamped with the
    instant it is meant for, e.g. two periods ahead) reaches the loop before
    its period whatever the middleware's jitter, so no cycle runs on the
    previous period's reference -- a miss a high-gain loop turns into an
    error step that rings the plant's resonance. Unstamped setpoints cannot
    do this: the loop cannot tell this period's from the last.

    Each cycle takes every pending sample due by its time (stamp at or before
    the cycle's time plus half a period, the tolerance for the two processes'
    clock readings); the newest of them is the reference. A sample stamped
    in the past is due at once (a late stream, or one stamped at publication,
    behaves as an unstamped one). Refused, each counted: a sample no newer
    than one already taken (:attr:`superseded`: out of order), one stamped
    more than ``max_ahead_ns`` ahead (:attr:`too_far_ahead`), one arriving
    with ``max_pending`` samples already waiting (:attr:`overflow`). Values
    are not checked here (the caller checks and counts them first).
    All times in ns on one clock (the caller's; the controller node's is the
    wall clock of the stamps).

    Parameters
    ----------
    period_ns : int
        The loop's period (ns), > 0.
    max_ahead_ns : int
        Latest accepted stamp, relative to the arrival time (ns), > 0.
    max_pending : int
        Samples waiting at most, >= 1.

    Raises
    ------
    ValueError
        A non-positive period or horizon, ``max_pending`` < 1.
    """

    def __init__(self, period_ns: int, max_ahead_ns: int = 1_000_000_000,
                 max_pending: int = 1024) -> None:
        if not (isinstance(period_ns, int) and period_ns > 0):
            raise ValueError(f"period_ns must be an int > 0, got {period_ns!r}")
        if not (isinstance(max_ahead_ns, int) and max_ahead_ns > 0):
            raise ValueError(f"max_ahead_ns must be an int > 0, got {max_ahead_ns!r}")
        if not (isinstance(max_pending, int) and max_pending >= 1):
            raise ValueError(f"max_pending must be an int >= 1, got {max_pending!r}")
        self.period_ns = period_ns
        self.max_ahead_ns = max_ahead_ns
        self.max_pending = max_pending
        self._stamps: list[int] = []  # pending, ascending
        self._values: list[float] = []
        self.last_stamp_ns = -1  # stamp of the last sample taken; -1: none yet
        self.taken = 0  # samples that became the reference
        self.passed_over = 0  # due samples a newer due one replaced in the same cycle
        self.superseded = 0
        self.too_far_ahead = 0
        self.overflow = 0

    @property
    def pending(self) -> int:
        """Samples waiting for their time."""
        return len(self._stamps)

    @property
    def refused(self) -> int:
        """Samples refused so far (superseded, too far ahead, overflow)."""
        return self.superseded + self.too_far_ahead + self.overflow

    def add(self, value: float, stamp_ns: int, arrival_ns: int) -> bool:
        """Queue ``value`` for ``stamp_ns``; return False (counted) if refused."""
        if stamp_ns <= self.last_stamp_ns:
            self.superseded += 1
            return False
        if stamp_ns > arrival_ns + self.max_ahead_ns:
            self.too_far_ahead += 1
            return False
        i = bisect.bisect_right(self._stamps, stamp_ns)
        if i > 0 and self._stamps[i - 1] == stamp_ns:  # a repeat of that instant: newest wins
            self._values[i - 1] = value
            return True
        if len(self._stamps) >= self.max_pending:
            self.overflow += 1
            return False
        self._stamps.insert(i, stamp_ns)
        self._values.insert(i, value)
        return True

    def take(self, now_ns: int) -> float | None:
        """The newest sample due at ``now_ns`` (those before it are dropped), or None."""
        stamps = self._stamps
        if not stamps or stamps[0] > now_ns + self.period_ns // 2:
            return None
        n = bisect.bisect_right(stamps, now_ns + self.period_ns // 2)
        value = self._values[n - 1]
        self.last_stamp_ns = stamps[n - 1]
        self.taken += 1
        self.passed_over += n - 1
        del stamps[:n], self._values[:n]
        return value

    def clear(self) -> None:
        """Drop the pending samples (the counters stay)."""
        self._stamps.clear()
        self._values.clear()


def command_for_tick(newest: tuple[float, int], previous: tuple[float, int],
                     deadline_ns: int) -> tuple[float, int]:
    """The command (value, stamp ns) a tick due at ``deadline_ns`` can have had.

    A tick that runs late (its process starved, a caught-up tick) may find a
    command stamped after its deadline: one meant for a later tick, which at
    the tick's own time did not exist yet -- applying it puts the command a
    period early, a one-sample pulse that rings the plant like a late one.
    So: ``newest`` if stamped at or before the deadline, else ``previous``
    (the one received before it) if that is, else ``newest`` (nothing older
    is known: as before). A stamp of 0 means none.
    """
    if newest[1] <= deadline_ns:
        return newest
    if 0 < previous[1] <= deadline_ns:
        return previous
    return newest


class MissingCommandEstimator:
    """An actuator's command for a tick whose own command has not arrived.

    The command for a tick is the one sent during the period before it
    (stamped at or after that period's start, ``boundary_ns``). When the
    newest command is older -- late in transit, the controller late or
    skipped, the actuator's own process starved at its tick -- holding it
    errs by the command's change over the missing periods, a step that rings
    a lightly damped plant. Instead the newest real command ``u1`` is moved
    on by the command's own trend, bounded:

    * ``n`` = periods missing (1 for the previous tick's command), at most
      ``max_periods`` (then the estimate stays there);
    * per period the *smaller* of the last step ``u1 - u0`` and the mean step
      over the last ``trend_periods`` periods, and only when the two have the
      same sign -- an oscillating command (ringing) or one at a reversal is
      held as it is; so the estimate lies between the held command and both
      linear extrapolations, never beyond the command's trend;
    * only from ``trend_periods + 1`` real commands spanning at most twice
      ``trend_periods`` periods (each command's period from its stamp on the
      tick grid; steps per period, so commands lost in between -- a burst
      of late ones of which the middleware kept the newest -- still give the
      trend): after a longer gap, a restart or at a lower rate it holds;
    * within ``[lo, hi]`` (the driver's range), or no further beyond it than ``u1``;
    * a late *stream* is held: once ``max_periods`` ticks in a row found a
      new command that was still not this tick's (every command a period
      late: a controller out of phase, a slower one), the newest is held as it
      is until a tick gets its own command again -- no prediction in the loop
      for good, only across a transient.

    Non-finite commands must be refused by the caller before :meth:`command`.

    Parameters
    ----------
    period_ns : int
        The actuator's period (ns), > 0.
    trend_periods : int
        Periods of the mean-step baseline, >= 1 (5 at 1 kHz: one period of a
        200 Hz ringing, which then cancels out of the mean).
    max_periods : int
        Longest extrapolation (periods), >= 1.
    lo, hi : float
        Bounds of the estimate (not of a real command).

    Raises
    ------
    ValueError
        A non-positive period, ``trend_periods`` or ``max_periods`` < 1, ``lo`` > ``hi``.
    """

    def __init__(self, period_ns: int, trend_periods: int = 5, max_periods: int = 3,
                 lo: float = -math.inf, hi: float = math.inf) -> None:
        if not (isinstance(period_ns, int) and period_ns > 0):
            raise ValueError(f"period_ns must be an int > 0, got {period_ns!r}")
        if not (isinstance(trend_periods, int) and trend_periods >= 1):
            raise ValueError(f"trend_periods must be an int >= 1, got {trend_periods!r}")
        if not (isinstance(max_periods, int) and max_periods >= 1):
            raise ValueError(f"max_periods must be an int >= 1, got {max_periods!r}")
        if not lo <= hi:
            raise ValueError(f"lo {lo!r} must be <= hi {hi!r}")
        self.period_ns = period_ns
        self.trend_periods = trend_periods
        self.max_periods = max_periods
        self.lo, self.hi = float(lo), float(hi)
        self._hist: deque[tuple[int, float]] = deque(maxlen=trend_periods + 1)  # (period, u)
        self._tick_ns = -1  # the newest stamp at the previous tick
        self._late = 0  # ticks in a row whose newest command was new but not theirs
        self.missing = 0  # ticks whose command was missing
        self.estimated = 0  # of them, run on an estimate (not held)

    def reset(self) -> None:
        """Forget the command history (the next estimate needs a full one again)."""
        self._hist.clear()
        self._late = 0

    def _step(self) -> float:
        h = self._hist
        if len(h) <= self.trend_periods:
            return 0.0
        span = h[-1][0] - h[0][0]
        if span > 2 * self.trend_periods:
            return 0.0  # commands too far apart: no trend to speak of
        last = (h[-1][1] - h[-2][1]) / (h[-1][0] - h[-2][0])
        mean = (h[-1][1] - h[0][1]) / span
        if last > 0.0 and mean > 0.0:
            return min(last, mean)
        if last < 0.0 and mean < 0.0:
            return max(last, mean)
        return 0.0

    def command(self, u1: float, ns1: int, boundary_ns: int) -> float:
        """This tick's command from the newest valid one ``(u1, ns1)`` (value, stamp ns)."""
        h = self._hist
        T = self.period_ns
        off = boundary_ns % T  # the tick grid on the stamps' clock
        p1 = (ns1 - off) // T  # the period the command was sent in
        if not h or p1 > h[-1][0]:
            h.append((p1, u1))
        elif p1 < h[-1][0]:  # older than one seen (clock step, restart): start over
            h.clear()
            h.append((p1, u1))
        else:  # a repeat of that period (a second command in it): the newest counts
            h[-1] = (p1, u1)
        new, self._tick_ns = ns1 != self._tick_ns, ns1
        if ns1 >= boundary_ns:
            self._late = 0
            return u1
        self.missing += 1
        if new:
            self._late += 1
        if self._late > self.max_periods:
            return u1  # a late stream: held as it is
        step = self._step()
        if step == 0.0:
            return u1
        n = min((boundary_ns - off) // T - p1, self.max_periods)
        est = u1 + n * step
        est = min(max(est, min(self.lo, u1)), max(self.hi, u1))
        self.estimated += 1
        return est
