"""A subscription the fixed-rate loop thread takes from directly, without an executor.

Why: at 1 kHz an executor thread woken for every message costs ~140 us of CPU
per message (EventsExecutor; ~420 us SingleThreadedExecutor) and, holding the
GIL meanwhile, delays the loop thread. The loop takes the latest sample itself
at its cycle (``rcl_take``, ~1 us when nothing is there) and, if the sample of
this period has not arrived yet, waits for it in ``rcl_wait`` (the GIL is
released) up to a bounded time. The subscription is an ordinary DDS reader
(same QoS, visible in the graph, remapped like any other), but it is not in
the node's entity lists, so no executor serves it.

Samples of a flat message type (``msg_defs/StampedScalar``,
``std_msgs/Float64``, ...) are taken as their CDR bytes and decoded by
:class:`phaser_ros.ros.wire.CdrReader` into read-only records with the
message's attributes (``sample.value``, ``sample.header.stamp.sec``): the
typed take builds the message through the Python classes' ``__init__`` and
setters, ~4x the cost (``phaser-ros bench core``, "middleware"). A sample
that does not decode is counted (``undecodable``), logged and skipped. Other
types are taken as messages.

This uses rclpy's C extension (``rclpy.impl.implementation_singleton``),
which ``rclpy.Node.create_subscription`` and ``rclpy.wait_for_message`` are
built on; it is not a public API, so the node keeps the executor path as an
option (``input_mode: executor``).
"""

from __future__ import annotations

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import QoSProfile
from rclpy.type_support import check_for_type_support

from phaser_ros.ros.wire import CdrReader

__all__ = ["DirectSubscription"]


class DirectSubscription:
    """Latest-sample reader for one topic, taken from the calling thread.

    Parameters
    ----------
    node : rclpy.node.Node
        Owner (name, namespace, remapping, context).
    msg_type : type
        Message class.
    topic : str
        Topic name (relative names resolve in the node's namespace).
    qos : rclpy.qos.QoSProfile
        Reader QoS.
    decode : bool
        Take flat message types as bytes and decode them into records (the
        module docstring); False, or a type :class:`CdrReader` refuses:
        take messages.
    decoder : callable(bytes) -> object, optional
        Take the samples as CDR bytes and decode them with this function
        instead (a ``ValueError`` from it: counted in ``undecodable``,
        skipped); for a type :class:`CdrReader` does not cover
        (:func:`phaser_ros.ros.channels.read_channel_values`).

    Attributes
    ----------
    undecodable : int
        Samples skipped because their bytes did not decode.
    """

    def __init__(self, node, msg_type, topic: str, qos: QoSProfile, decode: bool = True,
                 decoder=None) -> None:
        check_for_type_support(msg_type)
        self.msg_type = msg_type
        self._record = decoder
        if decode and decoder is None:
            try:
                self._record = CdrReader(msg_type).record
            except ValueError:
                pass  # not flat: typed take
        self._raw = self._record is not None
        self.undecodable = 0
        self._logger = node.get_logger()
        with node.handle:
            self._handle = _rclpy.Subscription(node.handle, msg_type, topic,
                                               qos.get_c_qos_profile())
        self.topic_name = self._handle.get_topic_name()
        self._wait_set = _rclpy.WaitSet(1, 0, 0, 0, 0, 0, node.context.handle)
        self._closed = False

    def _take(self):
        """rclpy's ``(sample, info)`` with the sample decoded, or None (skips undecodable ones)."""
        while True:
            taken = self._handle.take_message(self.msg_type, self._raw)
            if taken is None or not self._raw:
                return taken
            try:
                return self._record(taken[0]), taken[1]
            except ValueError as exc:
                self.undecodable += 1
                if self.undecodable == 1 or self.undecodable % 1000 == 0:
                    self._logger.warning(f"{self.topic_name}: sample skipped, it does not "
                                         f"decode ({exc}); {self.undecodable} so far")

    def take(self):
        """The next sample, or None if the reader holds none (never blocks)."""
        taken = self._take()
        return None if taken is None else taken[0]

    def drain(self, handle, limit: int = 64) -> int:
        """Pass every sample the reader holds to ``handle`` (at most ``limit``); return how many."""
        n = 0
        while n < limit:
            taken = self._take()
            if taken is None:
                break
            handle(taken[0])
            n += 1
        return n

    def take_received(self):
        """``(sample, received_ns)``: the next sample and when this host's middleware received
        it (wall clock, ns); ``(None, 0)`` if the reader holds none (never blocks)."""
        taken = self._take()
        if taken is None:
            return None, 0
        return taken[0], taken[1].get("received_timestamp") or 0

    def wait(self, timeout_s: float) -> bool:
        """Block (GIL released) until a sample is there or ``timeout_s`` passes."""
        ws = self._wait_set
        ws.clear_entities()
        ws.add_subscription(self._handle)
        ws.wait(max(0, int(timeout_s * 1e9)))
        return bool(ws.get_ready_entities("subscription"))

    def get_publisher_count(self) -> int:
        """Number of matched publishers."""
        return self._handle.get_publisher_count()

    def destroy(self) -> None:
        """Release the reader (idempotent); call after the loop thread stopped."""
        if not self._closed:
            self._closed = True
            self._wait_set.destroy_when_not_in_use()
            self._handle.destroy_when_not_in_use()
