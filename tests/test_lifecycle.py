"""Managed nodes over real DDS, through the services the ``ros2 lifecycle`` CLI uses.

Properties checked (the four nodes in child processes; the test is a client
of ``<node>/get_state``, ``change_state``, ``get_available_states``,
``get_available_transitions`` and a reader of ``<node>/transition_event``,
as ``ros2 lifecycle get/set/list/nodes`` are):

* ``ros2 lifecycle nodes``: every node of the graph (actuator, controller,
  monitor, setpoint) offers ``<node>/get_state`` of type
  ``lifecycle_msgs/srv/GetState`` (the CLI's own graph query);
* every transition: a node started with ``autostart`` false is
  *unconfigured* and publishes nothing; configure -> inactive (still
  silent: the setpoint is a lifecycle publisher), activate -> active
  (publishing), deactivate -> inactive (silent again), cleanup ->
  unconfigured, configure, activate, shutdown -> finalized; each
  transition's event is on ``transition_event`` in that order, the
  available transitions are the ones the state allows, and a transition the
  state does not allow is refused with the state unchanged;
* a refused configure: a controller whose ``model_file`` does not exist
  stays up *unconfigured* (autostart true: it does not exit), the reason is
  in its ``/diagnostics`` ``lifecycle`` status and log; a second configure is
  refused the same way; once the parameter is fixed (accepted while
  unconfigured) configure succeeds and the node activates;
* deactivating the controller silences ``command`` (nothing stamped after
  the reply) and holds the loop open; re-activating it is bumpless: the
  first command within 0.02 input units of the command the actuator held,
  no later step above 0.02 (the bound of the ``~/enable`` test), the output
  within 0.06 of the setpoint;
* deactivating the actuator applies its ``safe_command`` at once: every
  ``command_applied`` stamped after the reply (it returns once a tick
  applied it, well within one ``command_timeout_s``) is the safe command,
  while ``displacement`` keeps being published (inactive: reading, not
  accepting commands), and ``/diagnostics`` says so;
* a design change accepted (a successful reply means "accepted, building")
  whose design then fails is observable without the log: ``controller:
  design`` reports the failed design with its parameters and the reason,
  and the parameters are set back; a design that builds is reported
  ``in force``.
"""

from __future__ import annotations

import math

import pytest

import conftest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from lifecycle_msgs.msg import State, TransitionEvent  # noqa: E402
from lifecycle_msgs.srv import GetAvailableStates, GetState  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from msg_defs.msg import ControllerState, StampedScalar  # noqa: E402
from phaser_ros.ros.qos import (CONTROL_QOS, SETPOINT_QOS, SETPOINT_STREAM_QOS,  # noqa: E402
                                STATE_READER_QOS)
from phaser_ros.ros.stamps import stamp_to_ns  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

START_S = 90.0  # node start-up under load (python + rclpy imports, discovery, the design)
TOL = 0.06
BUMP = 0.02
ACTUATOR_SAFE = 0.25
EVENT_QOS = QoSProfile(depth=100)  # reliable, volatile: rcl's transition_event publisher


# ---------------------------------------------------------------- the CLI's calls
def get_state(probe, node: str) -> str:
    """``ros2 lifecycle get <node>``."""
    resp = probe.client.call(GetState, f"{node}/get_state", GetState.Request(), 15.0, retries=1)
    return resp.current_state.label


def available_transitions(probe, node: str) -> dict[str, int]:
    return probe.available_transitions(node)


def set_state(probe, node: str, label: str, timeout_s: float = 60.0) -> bool:
    return probe.set_state(node, label, timeout_s)


def lifecycle_nodes(probe) -> set[str]:
    """``ros2 lifecycle nodes``: nodes offering ``<node>/get_state`` (lifecycle_msgs/GetState)."""
    found = set()
    for name, ns in probe.node.get_node_names_and_namespaces():
        full = (ns.rstrip("/") + "/" + name) if ns != "/" else "/" + name
        for srv, types in probe.node.get_service_names_and_types_by_node(name, ns):
            if srv == f"{full}/get_state" and "lifecycle_msgs/srv/GetState" in types:
                found.add(full)
    return found


def wait_state(probe, node: str, label: str, timeout_s: float = START_S) -> None:
    probe.client.wait_for_service(GetState, f"{node}/get_state", timeout_s)
    probe.wait_for(lambda: get_state(probe, node) == label, timeout_s, f"{node} {label}")


# ---------------------------------------------------------------------- the graph
@pytest.fixture(scope="module")
def graph(_node_log_dir):
    """actuator, controller, monitor (autostart) and a setpoint generator (autostart false,
    on a topic of its own so that it never feeds the controller); one probe."""
    started = []
    probe = RosProbe("test_lifecycle_probe")
    spawn = conftest.spawn_node
    try:
        spawn("actuator", params={"safe_command": ACTUATOR_SAFE, "command_timeout_s": 30.0},
              log_dir=_node_log_dir, registry=started)
        spawn("controller", log_dir=_node_log_dir, registry=started)
        spawn("monitor", log_dir=_node_log_dir, registry=started)
        spawn("setpoint", "-r", "setpoint_stamped:=lifecycle_test_setpoint",
              params={"autostart": False, "stamped": True}, log_dir=_node_log_dir,
              registry=started)
        for node in ("/actuator", "/controller", "/monitor"):
            wait_state(probe, node, "active")
        wait_state(probe, "/setpoint", "unconfigured")
        yield probe, started
    finally:
        probe.close()
        for node in reversed(started):
            code = node.stop()
            print(f"\n--- {node!r} exit {code}; output:\n{node.output()[-3000:]}")


def test_the_four_nodes_are_managed_nodes(graph):
    probe, _ = graph
    want = {"/actuator", "/controller", "/monitor", "/setpoint"}
    probe.wait_for(lambda: want <= lifecycle_nodes(probe), 30.0, "the four lifecycle nodes")
    states = probe.client.call(GetAvailableStates, "/actuator/get_available_states",
                               GetAvailableStates.Request(), 30.0).available_states
    labels = {s.label for s in states}
    assert {"unconfigured", "inactive", "active", "finalized"} <= labels, labels


def test_every_transition_and_the_lifecycle_publisher(graph):
    probe, _ = graph
    node = "/setpoint"
    events = probe.record(TransitionEvent, f"{node}/transition_event", EVENT_QOS)
    samples = probe.record(StampedScalar, "lifecycle_test_setpoint", SETPOINT_STREAM_QOS)
    probe.spin_for(2.0)
    assert get_state(probe, node) == "unconfigured"
    assert set(available_transitions(probe, node)) == {"configure", "shutdown"}
    assert len(samples) == 0, "an unconfigured node published"
    assert not set_state(probe, node, "activate"), "activate from unconfigured was accepted"
    assert get_state(probe, node) == "unconfigured"

    walk = [("configure", "inactive"), ("activate", "active"), ("deactivate", "inactive"),
            ("activate", "active"), ("deactivate", "inactive"), ("cleanup", "unconfigured"),
            ("configure", "inactive"), ("activate", "active"), ("shutdown", "finalized")]
    for label, goal in walk:
        n = len(samples)
        assert set_state(probe, node, label), f"{label} refused"
        assert get_state(probe, node) == goal, label
        if goal == "active":
            probe.wait_for(lambda: len(samples) > n + 50, 30.0, "setpoints while active")
        elif goal == "inactive" and label == "configure":
            probe.spin_for(1.0)
            assert len(samples) == n, "an inactive node published"
        elif goal == "inactive":  # after deactivate: samples in flight, then silence
            probe.spin_for(0.5)
            m = len(samples)
            probe.spin_for(1.0)
            assert len(samples) == m, "a deactivated node kept publishing"
        if goal == "inactive":
            assert set(available_transitions(probe, node)) == {"activate", "cleanup", "shutdown"}
        if goal == "active":
            assert set(available_transitions(probe, node)) == {"deactivate", "shutdown"}
    probe.wait_for(lambda: sum(e.goal_state.id in (State.PRIMARY_STATE_INACTIVE,
                                                   State.PRIMARY_STATE_ACTIVE,
                                                   State.PRIMARY_STATE_UNCONFIGURED,
                                                   State.PRIMARY_STATE_FINALIZED)
                               for e in events.items) >= len(walk), 30.0, "transition events")
    reached = [e.goal_state.label for e in events.items
               if e.goal_state.id in (State.PRIMARY_STATE_INACTIVE, State.PRIMARY_STATE_ACTIVE,
                                      State.PRIMARY_STATE_UNCONFIGURED,
                                      State.PRIMARY_STATE_FINALIZED)]
    assert reached == [goal for _, goal in walk], reached
    m = len(samples)
    probe.spin_for(1.0)
    assert len(samples) == m, "a finalized node published"
    _unsubscribe(probe, samples, events)


def test_refused_configure_stays_up_and_a_retry_succeeds(graph, tmp_path):
    probe, started = graph
    diags = probe.diagnostics()
    bad = str(tmp_path / "no_such_model.json")
    node = "/bad/controller_bad"
    # its own namespace: configured and active it must not command the graph's actuator
    ctl = conftest.spawn_node("controller", "-r", "__ns:=/bad", "-r", "__node:=controller_bad",
                              params={"model_file": bad}, registry=started,
                              log_dir=started[0].log_path.parent)
    probe.client.wait_for_service(GetState, f"{node}/get_state", START_S)
    probe.wait_for(lambda: "configure refused" in ctl.output(), START_S, "the refusal logged")
    assert ctl.proc.poll() is None, "a refused configure must not end the process"
    assert get_state(probe, node) == "unconfigured"
    probe.wait_for(lambda: diags.level("controller_bad: lifecycle") == "ERROR", 30.0,
                   "the refusal in /diagnostics")
    reason = diags.latest["controller_bad: lifecycle"][1]
    assert "configure refused" in reason and "model_file" in reason, reason

    assert not set_state(probe, node, "configure")  # the same file: refused again
    assert get_state(probe, node) == "unconfigured"

    (result,) = probe.client.set_parameters(node, {"model_file": ""}, timeout_s=30.0)
    assert result.successful, result.reason
    assert set_state(probe, node, "configure", timeout_s=START_S)
    assert get_state(probe, node) == "inactive"
    assert set_state(probe, node, "activate")
    assert get_state(probe, node) == "active"
    probe.wait_for(lambda: diags.level("controller_bad: lifecycle") == "OK", 30.0,
                   "lifecycle OK once active")
    assert ctl.stop() == 0


def _publish_until_settled(probe, pub, states, value: float) -> None:
    def settled():
        pub.publish(Float64(data=value))
        tail = states.items[-100:]
        return len(tail) == 100 and all(s.reference == value and abs(s.feedback - value) < TOL
                                        for s in tail)
    probe.wait_for(settled, 60.0, f"the loop settled at {value}")


def _unsubscribe(probe, *recorders) -> None:
    """Drop 1 kHz recorders once read: the probe must keep answering its service calls."""
    for rec in recorders:
        probe.node.destroy_subscription(rec.subscription)


def test_deactivate_and_reactivate_the_loop(graph):
    probe, _ = graph
    # best effort, as the monitor reads it: a probe starved by the machine's load drops
    # states (gaps in cycle) instead of queueing them in front of its service replies
    states = probe.record(ControllerState, "controller_state", STATE_READER_QOS)
    diags = probe.diagnostics()
    pub = probe.publisher(Float64, "setpoint", SETPOINT_QOS)
    _publish_until_settled(probe, pub, states, 1.5)

    # controller inactive: command silent, loop open, the actuator holds the last command
    commands = probe.record(StampedScalar, "command", CONTROL_QOS,
                            transform=lambda m: stamp_to_ns(m.header.stamp))
    probe.wait_for(lambda: len(commands) > 10, 30.0, "commands while active")
    assert set_state(probe, "/controller", "deactivate")
    t_reply = probe.node.get_clock().now().nanoseconds
    probe.spin_for(1.0)
    _unsubscribe(probe, commands)
    late = [ns for ns in commands.items if ns > t_reply]
    assert not late, f"{len(late)} commands stamped after the deactivate reply"
    n0 = len(states)
    probe.wait_for(lambda: len(states) > n0 + 200, 30.0, "controller_state while inactive")
    assert not any(s.enabled for s in states.items[n0:])
    held = states.items[-1].output

    # re-activate: bumpless from the held command
    n1 = len(states)
    assert set_state(probe, "/controller", "activate")
    probe.wait_for(lambda: sum(s.enabled for s in states.items[n1:]) > 500, 30.0,
                   "500 cycles after the re-activation")
    _unsubscribe(probe, states)
    after = states.items[n1:]
    k = next(i for i, s in enumerate(after) if s.enabled)
    assert abs(after[k].output - held) < BUMP, (after[k].output, held)
    steps = [abs(b.output - a.output) for a, b in zip(after[k:], after[k + 1:])
             if b.cycle == a.cycle + 1]  # consecutive cycles only (best effort: gaps)
    assert len(steps) > 100 and max(steps) < BUMP, (len(steps), max(steps))
    assert all(abs(s.feedback - 1.5) < TOL for s in after[k:])

    # actuator inactive: the safe command at once, the displacement still published
    applied = probe.record(StampedScalar, "command_applied", CONTROL_QOS,
                           transform=lambda m: (stamp_to_ns(m.header.stamp), m.value))
    disp = probe.record(StampedScalar, "displacement", CONTROL_QOS, transform=lambda m: m.value)
    probe.wait_for(lambda: len(applied) > 10, 30.0, "command_applied while active")
    assert set_state(probe, "/actuator", "deactivate")
    t_reply = probe.node.get_clock().now().nanoseconds
    m = len(disp)
    probe.wait_for(lambda: sum(ns > t_reply for ns, _ in applied.items) > 100, 30.0,
                   "command_applied after the deactivation")
    _unsubscribe(probe, applied, disp)
    after = [v for ns, v in applied.items if ns > t_reply]
    assert set(after) == {ACTUATOR_SAFE}, sorted(set(after))[:10]
    assert len(disp) > m + 50, "an inactive actuator stopped reading"
    assert all(math.isfinite(y) for y in disp.items[m:])
    probe.wait_for(lambda: (diags.value("actuator: command", "Applied command")
                            == f"{ACTUATOR_SAFE:g}"
                            and diags.latest["actuator: lifecycle"][2]["State"] == "inactive"),
                   30.0, "the inactive actuator's report")
    assert set_state(probe, "/actuator", "activate")
    assert get_state(probe, "/actuator") == "active"


def test_a_design_that_fails_after_acceptance_is_reported(graph, tmp_path):
    """The parameter contract: 'accepted, building', then the outcome in /diagnostics.

    The model file passes the on-set check (it is read there) and is removed
    right after the reply, before the worker process (seconds of imports)
    reads it again: the design fails after the change was accepted.
    """
    import json

    import numpy as np

    from phaser_ros.core.inverse import GridEverett, PreisachModel

    probe, _ = graph
    diags = probe.diagnostics()
    before = probe.client.get_parameters("/controller", ["mode", "model_file"], timeout_s=30.0)
    model = PreisachModel(GridEverett(-5.0, 5.0, np.tril(np.full((8, 8), 0.02))), 1.0)
    path = tmp_path / "gone.identification.json"
    path.write_text(json.dumps({"preisach_model": model.to_dict()}))
    result = probe.client.set_parameters_atomically(
        "/controller", {"model_file": str(path), "mode": "inverse_preisach"}, timeout_s=30.0)
    path.unlink()
    assert result.successful, result.reason  # accepted, building (the reply carries no reason)

    def failed():
        outcome = diags.value("controller: design", "Last design outcome") or ""
        return outcome.startswith("failed") and diags.level("controller: design") == "WARN"
    probe.wait_for(failed, 120.0, "the failed design in /diagnostics")
    outcome = diags.value("controller: design", "Last design outcome")
    assert "model_file" in outcome and str(path) in outcome, outcome
    assert diags.value("controller: design", "Last design parameters") == "mode, model_file"
    probe.wait_for(lambda: probe.client.get_parameters("/controller", ["mode", "model_file"],
                                                       timeout_s=30.0)
                   == before, 60.0, "the parameters set back")

    # and one that builds: in force, reported as such
    (result,) = probe.client.set_parameters("/controller", {"angle_deg": 3.0}, timeout_s=30.0)
    assert result.successful, result.reason
    probe.wait_for(lambda: diags.value("controller: design", "Last design outcome") == "in force"
                   and diags.value("controller: design", "Last design parameters")
                   == "angle_deg" and diags.level("controller: design") == "OK", 120.0,
                   "the design in force")
