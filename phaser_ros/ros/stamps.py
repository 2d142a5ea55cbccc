"""``builtin_interfaces/Time`` <-> integer nanoseconds (no rclpy: bag readers use it too).

>>> from types import SimpleNamespace as NS
>>> t = NS(sec=0, nanosec=0)
>>> set_time(t, 1_700_000_000_123_456_789); (t.sec, t.nanosec)
(1700000000, 123456789)
>>> stamp_to_ns(t)
1700000000123456789
"""

from __future__ import annotations

__all__ = ["stamp_to_ns", "set_time", "set_stamp"]


def stamp_to_ns(stamp) -> int:
    """``builtin_interfaces/Time`` (or anything with ``sec``/``nanosec``) -> int nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def set_time(stamp, ns: int) -> None:
    """Write ``ns`` (int nanoseconds since the epoch) into a ``builtin_interfaces/Time`` in place."""
    stamp.sec, stamp.nanosec = divmod(int(ns), 1_000_000_000)


def set_stamp(header, ns: int) -> None:
    """Write ``ns`` into ``header.stamp`` in place."""
    set_time(header.stamp, ns)
