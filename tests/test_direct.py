"""DirectSubscription (phaser_ros.ros.direct) over real DDS, in this process.

Properties checked: an empty reader gives None and never blocks; ``wait``
returns False after its timeout when nothing comes and True as soon as a
sample is there (also when it was published from another thread while
waiting, the GIL released meanwhile); ``take`` gives the sample, once; the
topic resolves in the node's namespace like an ordinary subscription and
the reader is matched (publisher count, and the publisher sees it); no
executor serves it; destroy is idempotent; flat types are decoded from their
bytes (typed and raw publishes alike), undecodable bytes counted and skipped.
"""

from __future__ import annotations

import threading
import time

import pytest

pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from msg_defs.msg import StampedScalar  # noqa: E402
from phaser_ros.ros.direct import DirectSubscription  # noqa: E402
from phaser_ros.ros.qos import CONTROL_QOS, SETPOINT_QOS  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402
from phaser_ros.ros.wire import CdrWriter  # noqa: E402


def _matched(pub, sub, timeout_s=20.0) -> None:
    end = time.monotonic() + timeout_s
    while not (pub.get_subscription_count() > 0 and sub.get_publisher_count() > 0):
        assert time.monotonic() < end, "publisher and direct reader never matched"
        time.sleep(0.02)


def test_take_wait_and_graph():
    with RosProbe("test_direct_probe") as probe:
        node = probe.node
        sub = DirectSubscription(node, StampedScalar, "direct_test", CONTROL_QOS)
        assert sub.topic_name == "/direct_test"
        assert sub.take() is None
        t0 = time.monotonic()
        assert sub.wait(0.05) is False
        assert time.monotonic() - t0 >= 0.04
        pub = node.create_publisher(StampedScalar, "direct_test", CONTROL_QOS)
        _matched(pub, sub)
        # not in the node's entity lists: no executor would serve it
        assert all(s.topic_name != "/direct_test" for s in node.subscriptions)

        msg = StampedScalar(value=2.5)
        got = None
        for _ in range(100):  # best effort: the first samples may precede the match
            pub.publish(msg)
            if sub.wait(0.1):
                got = sub.take()
                break
        assert got is not None and got.value == 2.5
        assert sub.take() is None  # taken once

        # a sample published while the reader waits wakes it (and the GIL was free)
        counter = [0]

        def publish_later():
            for _ in range(20000):
                counter[0] += 1
            pub.publish(StampedScalar(value=-1.0))

        th = threading.Thread(target=publish_later)
        t0 = time.monotonic()
        th.start()
        assert sub.wait(5.0) is True
        assert time.monotonic() - t0 < 5.0
        th.join()
        assert counter[0] == 20000
        got = sub.take()
        assert got is not None and got.value == -1.0
        sub.destroy()
        sub.destroy()


def test_namespace_resolution_reliable_depth_one():
    with RosProbe("test_direct_ns_probe") as probe:
        import rclpy

        node = rclpy.create_node("direct_ns", namespace="/bench", context=probe.context)
        try:
            sub = DirectSubscription(node, StampedScalar, "setpoint_like", SETPOINT_QOS)
            assert sub.topic_name == "/bench/setpoint_like"
            pub = probe.node.create_publisher(StampedScalar, "/bench/setpoint_like",
                                              SETPOINT_QOS)
            _matched(pub, sub)
            for v in (1.0, 2.0, 3.0):  # reliable, depth 1: only the latest is kept
                pub.publish(StampedScalar(value=v))
            end = time.monotonic() + 5.0
            last = None
            while time.monotonic() < end and (last is None or last.value != 3.0):
                sub.wait(0.1)
                m = sub.take()
                last = m if m is not None else last
            assert last is not None and last.value == 3.0
            sub.destroy()
        finally:
            node.destroy_node()


def test_drain_hands_every_waiting_sample_over_in_order():
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    deep = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    with RosProbe("test_direct_drain_probe") as probe:
        sub = DirectSubscription(probe.node, StampedScalar, "direct_drain", deep)
        pub = probe.node.create_publisher(StampedScalar, "direct_drain", deep)
        _matched(pub, sub)
        for v in (1.0, 2.0, 3.0):
            pub.publish(StampedScalar(value=v))
        got = []
        end = time.monotonic() + 5.0
        while len(got) < 3 and time.monotonic() < end:
            sub.wait(0.1)
            sub.drain(lambda m: got.append(m.value))
        assert got == [1.0, 2.0, 3.0]
        assert sub.drain(got.append) == 0  # nothing left; never blocks
        for v in (4.0, 5.0, 6.0):
            pub.publish(StampedScalar(value=v))
        end = time.monotonic() + 5.0
        taken = []
        while len(taken) < 1 and time.monotonic() < end:
            sub.wait(0.1)
            sub.drain(lambda m: taken.append(m.value), limit=1)
        assert taken == [4.0]  # at most `limit` per call
        sub.drain(taken.append)

        # flat types are taken as bytes and decoded (phaser_ros.ros.wire): a typed and a raw
        # publish of the same message give the same record; bytes that are not the message
        # are counted and skipped, the next sample still comes
        typed = StampedScalar(value=-0.5)
        typed.header.stamp.sec, typed.header.stamp.nanosec = 1_765_000_000, 123_456_789
        typed.header.frame_id = "piezo é"
        pub.publish(typed)
        pub.publish(CdrWriter(StampedScalar).serialize(1_765_000_000, 123_456_789, "piezo é",
                                                       -0.5))
        pub.publish(b"\x00\x01\x00\x00\x01")  # too short
        pub.publish(StampedScalar(value=7.0))
        got = []
        end = time.monotonic() + 5.0
        while len(got) < 3 and time.monotonic() < end:
            sub.wait(0.1)
            sub.drain(got.append)
        assert [m.value for m in got] == [-0.5, -0.5, 7.0]
        assert got[0] == got[1] and got[0].header.frame_id == "piezo é"
        assert (got[0].header.stamp.sec, got[0].header.stamp.nanosec) == (1_765_000_000,
                                                                           123_456_789)
        assert sub.undecodable == 1
        sub.destroy()


# the private rclpy C-extension API this module stands on: fail loudly, naming what
# changed, when an rclpy upgrade moves it (DirectSubscription is the only user)
_PRIVATE_API = {
    "Subscription": ("take_message", "get_topic_name", "get_publisher_count",
                     "destroy_when_not_in_use"),
    "WaitSet": ("clear_entities", "add_subscription", "wait", "get_ready_entities",
                "destroy_when_not_in_use"),
}


def test_private_rclpy_api_used_by_direct_subscription_is_there():
    """rclpy.impl.implementation_singleton.rclpy_implementation still has the classes and
    methods ros/direct.py calls (rclpy 7.1.x, Jazzy); nothing else in phaser_ros uses it."""
    from pathlib import Path

    from rclpy.impl.implementation_singleton import rclpy_implementation as impl

    missing = [f"{cls}.{m}" for cls, methods in _PRIVATE_API.items()
               for m in ("",) + methods
               if not hasattr(impl, cls) or (m and not hasattr(getattr(impl, cls), m))]
    assert not missing, f"rclpy's private API changed; phaser_ros.ros.direct needs: {missing}"
    pkg = Path(__file__).resolve().parent.parent / "phaser_ros"
    users = sorted(str(p.relative_to(pkg)) for p in pkg.rglob("*.py")
                   if "implementation_singleton" in p.read_text())
    assert users == ["ros/direct.py"], users
