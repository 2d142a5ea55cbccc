"""Client side of the nodes' interfaces: parameters and services over DDS.

Used by ``phaser-ros demo`` and the node tests (the ``ros2`` command line is
not available from wheels): :class:`GraphClient` wraps a node and an
executor, calls services with timeouts, sets and gets parameters through the
standard ``rcl_interfaces`` services of another node, and waits for
conditions by spinning (events, not fixed sleeps).
"""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping

from rcl_interfaces.msg import SetParametersResult
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from std_srvs.srv import SetBool, Trigger

__all__ = ["GraphClient", "ServiceTimeout"]


class ServiceTimeout(TimeoutError):
    """A service did not appear or answer in time."""


class GraphClient:
    """Call services and parameters of other nodes from ``node``.

    Parameters
    ----------
    node : rclpy.node.Node
        The client node (its subscriptions are served while waiting).
    executor : rclpy.executors.Executor, optional
        Executor spinning ``node``; a SingleThreadedExecutor by default.
    """

    def __init__(self, node: Node, executor: Executor | None = None) -> None:
        self.node = node
        if executor is None:
            executor = SingleThreadedExecutor(context=node.context)
            executor.add_node(node)
        self.executor = executor
        self._clients: dict[tuple[type, str], Any] = {}

    # ------------------------------------------------------------------ waits
    def spin_for(self, duration_s: float) -> None:
        """Serve callbacks for ``duration_s`` seconds."""
        end = time.monotonic() + duration_s
        while (left := end - time.monotonic()) > 0:
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float,
                 what: str | Callable[[], str] = "condition") -> None:
        """Spin until ``predicate()`` is true; raise ``TimeoutError`` after ``timeout_s``.

        ``what`` names the condition in the error; a callable is called at the
        timeout (to say what was seen instead).
        """
        end = time.monotonic() + timeout_s
        while not predicate():
            left = end - time.monotonic()
            if left <= 0:
                text = what() if callable(what) else what
                raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {text}")
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    # --------------------------------------------------------------- services
    def client(self, srv_type: type, name: str):
        key = (srv_type, name)
        if key not in self._clients:
            self._clients[key] = self.node.create_client(srv_type, name)
        return self._clients[key]

    def wait_for_service(self, srv_type: type, name: str, timeout_s: float = 30.0) -> None:
        """Wait until service ``name`` has a server."""
        cli = self.client(srv_type, name)
        self.wait_for(cli.service_is_ready, timeout_s, f"service {name}")

    def call(self, srv_type: type, name: str, request=None, timeout_s: float = 10.0,
             retries: int = 0):
        """Call ``name`` and return its response (raise ServiceTimeout on timeout).

        ``retries``: for an idempotent service (a query), send the request again
        when no response came within ``timeout_s`` -- a response can be lost
        while the server's reply writer is still being matched with this
        client's reader (a known ROS 2 service race, worst on a loaded machine).
        """
        cli = self.client(srv_type, name)
        try:
            self.wait_for(cli.service_is_ready, timeout_s, f"service {name}")
        except TimeoutError as exc:
            raise ServiceTimeout(str(exc)) from None
        req = srv_type.Request() if request is None else request
        for attempt in range(retries + 1):
            future = cli.call_async(req)
            try:
                self.wait_for(future.done, timeout_s, f"a response from {name}")
                return future.result()
            except TimeoutError as exc:
                cli.remove_pending_request(future)
                if attempt == retries:
                    raise ServiceTimeout(str(exc) + (f" ({retries + 1} requests)" if retries
                                                     else "")) from None
        raise AssertionError("unreachable")

    def trigger(self, name: str, timeout_s: float = 10.0) -> tuple[bool, str]:
        """Call a ``std_srvs/Trigger`` service; return (success, message)."""
        res = self.call(Trigger, name, timeout_s=timeout_s)
        return res.success, res.message

    def set_bool(self, name: str, value: bool, timeout_s: float = 10.0) -> tuple[bool, str]:
        """Call a ``std_srvs/SetBool`` service; return (success, message)."""
        res = self.call(SetBool, name, SetBool.Request(data=bool(value)), timeout_s=timeout_s)
        return res.success, res.message

    # ------------------------------------------------------------- parameters
    @staticmethod
    def _msgs(values: Mapping[str, Any]):
        return [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]

    def set_parameters(self, target: str, values: Mapping[str, Any],
                       timeout_s: float = 10.0) -> list[SetParametersResult]:
        """Set parameters of node ``target`` one by one (``SetParameters``)."""
        req = SetParameters.Request(parameters=self._msgs(values))
        return list(self.call(SetParameters, f"{target}/set_parameters", req,
                              timeout_s).results)

    def set_parameters_atomically(self, target: str, values: Mapping[str, Any],
                                  timeout_s: float = 10.0) -> SetParametersResult:
        """Set parameters of node ``target`` all or none (``SetParametersAtomically``)."""
        req = SetParametersAtomically.Request(parameters=self._msgs(values))
        return self.call(SetParametersAtomically, f"{target}/set_parameters_atomically", req,
                         timeout_s).result

    def get_parameters(self, target: str, names, timeout_s: float = 10.0) -> dict[str, Any]:
        """Get parameters of node ``target`` as ``{name: python value}``."""
        names = list(names)
        res = self.call(GetParameters, f"{target}/get_parameters",
                        GetParameters.Request(names=names), timeout_s, retries=2)
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}

    def require(self, results) -> None:
        """Raise ``RuntimeError`` with the reasons if any result failed."""
        if isinstance(results, SetParametersResult):
            results = [results]
        bad = [r.reason for r in results if not r.successful]
        if bad:
            raise RuntimeError("parameter change refused: " + "; ".join(bad))
