"""This period's displacement: take what the reader holds, wait for the sample, bounded.

The single-channel controller (:meth:`phaser_ros.nodes.controller.ControllerNode._take_aligned`)
and the multi-channel one
(:meth:`phaser_ros.nodes.multi_controller.MultiControllerNode._take_displacement`)
take the displacement from the middleware on their loop thread
(:class:`phaser_ros.ros.direct.DirectSubscription`) and, when the newest
sample is older than this period's boundary, wait for this period's up to
``feedback_wait_us``. The wait is here, written once; what a node does when
it times out (the previous sample, or its last two extrapolated one period:
:func:`phaser_ros.core.supervisor.extrapolate_missing_sample`) stays in the
node, since its bookkeeping of samples differs (one value, or one per channel).

A reader here is anything with ``take() -> sample or None`` (never blocks)
and ``wait(timeout_s) -> bool`` (blocks until a sample is there, GIL
released), as :class:`~phaser_ros.ros.direct.DirectSubscription` has.
"""

from __future__ import annotations

from typing import Any, Callable

from .base import monotonic

__all__ = ["take_all", "wait_for_sample", "ALREADY_IN", "WAITED", "TIMED_OUT"]

#: :func:`wait_for_sample` results (also the controller trace's ``fb`` codes 0, 1, 2)
ALREADY_IN, WAITED, TIMED_OUT = 0, 1, 2


def take_all(sub, handle: Callable[[Any], None]) -> None:
    """Hand every sample ``sub`` holds to ``handle``, oldest first (never blocks)."""
    sample = sub.take()
    while sample is not None:  # depth 1: normally at most one
        handle(sample)
        sample = sub.take()


def wait_for_sample(sub, handle: Callable[[Any], None], newest_ns: Callable[[], int],
                    boundary_ns: int, wait_s: float) -> int:
    """Wait, at most ``wait_s``, until a sample stamped at or after ``boundary_ns`` was handled.

    Call it after :func:`take_all`. Every sample that arrives meanwhile is
    passed to ``handle`` (an older one -- the previous period's, late --
    too: it is the fallback if none newer comes).

    Parameters
    ----------
    sub : reader
        ``take()`` and ``wait(timeout_s)`` (module docstring).
    handle : callable(sample)
        The node's handler; it updates what ``newest_ns`` reads.
    newest_ns : callable() -> int
        The stamp (ns, wall clock) of the newest sample handled so far.
    boundary_ns : int
        This period's boundary (ns, wall clock): a sample stamped at or
        after it is this period's (or, when the cycle is catching up, a
        later one's).
    wait_s : float
        Longest wait (s), > 0.

    Returns
    -------
    int
        :data:`ALREADY_IN` (0) the sample was in before any wait,
        :data:`WAITED` (1) it came within the wait, :data:`TIMED_OUT` (2) it
        did not (the caller counts the timeout and chooses its fallback).
    """
    if newest_ns() >= boundary_ns:
        return ALREADY_IN
    end = monotonic() + wait_s
    remaining = wait_s
    while sub.wait(remaining):
        take_all(sub, handle)
        if newest_ns() >= boundary_ns:
            return WAITED
        remaining = end - monotonic()  # that was an older period's, late: wait on
        if remaining <= 0.0:
            break
    return TIMED_OUT
