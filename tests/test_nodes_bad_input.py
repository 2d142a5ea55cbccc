"""Bad input over real DDS: non-finite and out-of-range setpoints, stale feedback.

Properties checked
------------------
* a NaN, +inf or -inf setpoint never reaches ``command``: every command
  published is finite, the controller keeps the last valid setpoint as its
  reference, and the refusals are counted in
  ``controller_state.rejected_setpoints`` and in ``/diagnostics``
  (``controller: setpoint`` WARN with the non-finite count; the monitor's
  ``monitor: setpoints`` WARN too);
* a setpoint outside ``[setpoint_min, setpoint_max]`` is refused and counted
  as out of range -- not clamped: the reference stays at the last valid one;
* no displacement (actuator absent, or stopped for longer than
  ``displacement_timeout_s + stale_hold_s``): the controller commands
  ``safe_command`` and reports ``controller: feedback`` ERROR; it closes the
  loop again when the feedback returns.
"""

from __future__ import annotations

import math

import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402

from msg_defs.msg import ControllerState, StampedScalar  # noqa: E402
from phaser_ros.ros.qos import CONTROL_QOS, SETPOINT_QOS, STATE_QOS  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

START_S = 90.0  # node start-up on a loaded 2-core machine (imports, discovery)


@pytest.fixture
def probe():
    p = RosProbe("test_bad_input_probe")
    yield p
    p.close()


def test_non_finite_and_out_of_range_setpoints_never_reach_command(spawn_node, probe):
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    commands = probe.record(StampedScalar, "command", CONTROL_QOS, transform=lambda m: m.value)
    diags = probe.diagnostics()
    pub = probe.publisher(Float64, "setpoint", SETPOINT_QOS)
    spawn_node("actuator")
    spawn_node("controller", params={"setpoint_min": -3.0, "setpoint_max": 3.0})
    spawn_node("monitor")
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    probe.client.wait_for_service(Trigger, "/monitor/reset", START_S)
    probe.wait_for(lambda: len(states) > 0 and pub.get_subscription_count() > 0, START_S,
                   "controller_state and the setpoint subscription")

    def send_until_taken(value: float) -> None:
        def taken():
            pub.publish(Float64(data=value))
            return states.last.reference == value
        probe.wait_for(taken, 10.0, f"setpoint {value} taken")

    send_until_taken(0.5)
    bad = [math.nan, math.inf, -math.inf, 3.5, -1e6]
    n_state = len(states)
    for k, v in enumerate(bad, start=1):
        # one message each (reliable, depth 1): wait for it before sending the next,
        # so that a later sample cannot replace it in the writer's history
        pub.publish(Float64(data=v))
        probe.wait_for(lambda: states.last.rejected_setpoints >= k, 10.0,
                       f"setpoint {v!r} counted as rejected")
    assert states.last.rejected_setpoints == len(bad)
    assert all(s.reference == 0.5 for s in states.items[n_state:]), \
        "a refused setpoint must not become the reference (no clamping either)"
    assert all(math.isfinite(u) for u in commands.items), "a non-finite value reached command"
    assert all(math.isfinite(s.output) for s in states.items)

    probe.wait_for(lambda: diags.value("controller: setpoint", "non-finite") == "3"
                   and diags.value("controller: setpoint", "out of range") == "2", 10.0,
                   "the rejected setpoints in the controller's diagnostics")
    assert diags.level("controller: setpoint") == "WARN" or any(
        name == "controller: setpoint" and level == "WARN" for name, level, _ in diags.history)
    probe.wait_for(lambda: diags.value("monitor: setpoints", "rejected_setpoints") == "5",
                   10.0, "the rejected setpoints in the monitor's diagnostics")
    assert any(name == "monitor: setpoints" and level == "WARN"
               for name, level, _ in diags.history)

    # the valid path still works after the refusals
    send_until_taken(-1.0)
    assert all(math.isfinite(u) for u in commands.items)


def test_stale_displacement_commands_safe_value_and_reports_error(spawn_node, probe):
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    commands = probe.record(StampedScalar, "command", CONTROL_QOS, transform=lambda m: m.value)
    diags = probe.diagnostics()
    safe = 0.25
    spawn_node("controller", params={"safe_command": safe, "displacement_timeout_s": 0.05})
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    # no actuator yet: no feedback at all
    probe.wait_for(lambda: len(commands) >= 50, START_S, "commands without feedback")
    assert set(commands.items) == {safe}
    probe.wait_for(lambda: diags.level("controller: feedback") == "ERROR", 10.0,
                   "feedback ERROR without an actuator")
    assert states.items and {s.output for s in states.items} == {safe}

    actuator = spawn_node("actuator")
    probe.wait_for(lambda: diags.level("controller: feedback") == "OK", START_S,
                   "feedback OK once the actuator runs")
    n = len(commands)
    probe.wait_for(lambda: len(commands) > n + 200, 10.0, "closed-loop commands")
    assert any(u != safe for u in commands.items[n:]), "the loop did not close again"

    actuator.stop()
    probe.wait_for(lambda: diags.level("controller: feedback") == "ERROR", 10.0,
                   "feedback ERROR after the actuator stopped")
    # held for stale_hold_s (0.5 s, a stalled actuator would resume without a kick), then safe
    n = len(commands)
    probe.wait_for(lambda: len(commands) > n + 50 and set(commands.items[-50:]) == {safe}, 10.0,
                   "safe command once the hold after the stop is over")
    assert int(diags.value("controller: feedback", "Stale events")) >= 1


@pytest.mark.parametrize("node", ["actuator", "controller", "monitor", "setpoint",
                                  "multi_actuator", "multi_controller", "multi_monitor"])
def test_unparsable_params_file_is_one_error_line_not_a_traceback(node, tmp_path):
    """rcl refuses a malformed ``--params-file`` in ``rclpy.init``: the node says so, exit 2."""
    import subprocess
    import sys

    from conftest import REPO, ros_env

    bad = tmp_path / "bad.yaml"
    bad.write_text(f"{node}:\n  ros__parameters:\n    rate_hz: [unclosed\n")
    proc = subprocess.run([sys.executable, "-m", f"phaser_ros.nodes.{node}", "--ros-args",
                           "--params-file", str(bad)], env=ros_env(), cwd=str(REPO),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert f"{node}: cannot start:" in proc.stderr and "params file" in proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
