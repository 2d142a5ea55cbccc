"""Test-side ROS helpers: a private rclpy context with recorders and a client.

Used by ``tests/test_nodes_*.py`` (real nodes in child processes over real
DDS; nothing mocked). :class:`RosProbe` owns a private ``Context`` (as in
rclpy's own tests), a node, an executor and a
:class:`~phaser_ros.ros.client.GraphClient`; :meth:`RosProbe.record`
subscribes to a topic and keeps every message it receives.
"""

from __future__ import annotations

from typing import Any, Callable

import rclpy
from rclpy.context import Context
from rclpy.signals import SignalHandlerOptions

from .client import GraphClient
from .diagnostics import LEVEL_NAMES
from .runtime import make_executor

__all__ = ["RosProbe", "TopicRecorder", "DiagnosticsRecorder"]


class TopicRecorder:
    """Keeps the messages of one subscription (optionally transformed)."""

    def __init__(self, transform: Callable[[Any], Any] | None = None) -> None:
        self.items: list[Any] = []
        self.subscription = None
        self._transform = transform

    def __call__(self, msg) -> None:
        self.items.append(msg if self._transform is None else self._transform(msg))

    def __len__(self) -> int:
        return len(self.items)

    @property
    def last(self):
        return self.items[-1] if self.items else None

    def clear(self) -> None:
        self.items.clear()


class DiagnosticsRecorder:
    """Latest ``/diagnostics`` status per name: ``{name: (level name, message, {key: value})}``."""

    def __init__(self) -> None:
        self.latest: dict[str, tuple[str, str, dict[str, str]]] = {}
        self.history: list[tuple[str, str, str]] = []

    def __call__(self, arr) -> None:
        for s in arr.status:
            level = LEVEL_NAMES.get(s.level[0] if isinstance(s.level, bytes) else s.level, "?")
            values = {kv.key: kv.value for kv in s.values}
            self.latest[s.name] = (level, s.message, values)
            self.history.append((s.name, level, s.message))

    def level(self, name: str) -> str | None:
        entry = self.latest.get(name)
        return None if entry is None else entry[0]

    def value(self, name: str, key: str) -> str | None:
        entry = self.latest.get(name)
        return None if entry is None else entry[2].get(key)


class RosProbe:
    """A private rclpy context with one node for a test (close it with :meth:`close`)."""

    def __init__(self, name: str = "phaser_test_probe") -> None:
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = make_executor(context=self.context)
        self.executor.add_node(self.node)
        self.client = GraphClient(self.node, self.executor)

    def record(self, msg_type, topic: str, qos, transform=None) -> TopicRecorder:
        """Subscribe ``topic`` and return the recorder of its messages."""
        rec = TopicRecorder(transform)
        rec.subscription = self.node.create_subscription(msg_type, topic, rec, qos)
        return rec

    def diagnostics(self) -> DiagnosticsRecorder:
        """Subscribe ``/diagnostics`` (reliable) and return the recorder."""
        from diagnostic_msgs.msg import DiagnosticArray

        from .qos import DIAGNOSTICS_QOS

        rec = DiagnosticsRecorder()
        self.node.create_subscription(DiagnosticArray, "/diagnostics", rec, DIAGNOSTICS_QOS)
        return rec

    def publisher(self, msg_type, topic: str, qos):
        return self.node.create_publisher(msg_type, topic, qos)

    def available_transitions(self, node: str) -> dict[str, int]:
        """``ros2 lifecycle list <node>``: label -> transition id."""
        from lifecycle_msgs.srv import GetAvailableTransitions

        resp = self.client.call(GetAvailableTransitions, f"{node}/get_available_transitions",
                                GetAvailableTransitions.Request(), 15.0, retries=1)
        return {t.transition.label: t.transition.id for t in resp.available_transitions}

    def set_state(self, node: str, label: str, timeout_s: float = 60.0) -> bool:
        """``ros2 lifecycle set <node> <label>``; False if refused or not available now."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        transitions = self.available_transitions(node)
        if label not in transitions:
            return False
        req = ChangeState.Request(transition=Transition(id=transitions[label], label=label))
        return self.client.call(ChangeState, f"{node}/change_state", req, timeout_s).success

    def wait_for(self, predicate, timeout_s: float, what: str = "condition") -> None:
        self.client.wait_for(predicate, timeout_s, what)

    def spin_for(self, duration_s: float) -> None:
        self.client.spin_for(duration_s)

    def close(self) -> None:
        try:
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> "RosProbe":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
