"""Controller parameters over the standard parameter services (rcl_interfaces).

Properties checked (a controller node in a child process, the test as a
client of its ``set_parameters`` / ``set_parameters_atomically`` /
``get_parameters`` services -- what ``ros2 param set`` uses):

* out-of-range values (descriptor ranges, enforced by rclpy), wrongly typed
  values (rclpy's static typing), invalid choices, crossed band edges, a band
  above Nyquist, mismatched table lengths, a non-increasing table and a
  read-only parameter are refused with a reason naming the problem;
* after each refusal the parameter server still holds the old value *and*
  the running filter is unchanged: in ``fixed`` mode the controller reports
  its live phaser angle in ``controller_state.phaser_angle_deg``;
* a valid change is applied to the running filter (the reported angle
  follows), and a table of a new length is accepted atomically.
"""

from __future__ import annotations

import math

import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from std_srvs.srv import SetBool  # noqa: E402

from msg_defs.msg import ControllerState  # noqa: E402
from phaser_ros.ros.qos import STATE_QOS  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

START_S = 90.0  # node start-up on a loaded 2-core machine (imports, discovery)
ANGLE = 2.0


@pytest.fixture(scope="module")
def controller():
    """One controller (fixed mode, angle 2 deg) for the whole module; a private probe."""
    import conftest

    node = conftest.spawn_node("controller", params={"mode": "fixed", "angle_deg": ANGLE})
    probe = RosProbe("test_params_probe")
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    try:
        probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
        probe.wait_for(lambda: len(states) > 0, START_S, "controller_state")
        yield probe, states
    finally:
        probe.close()
        code = node.stop()
        print(f"\n--- controller exit {code}; output:\n{node.output()[-3000:]}")


def _running_angle(probe, states) -> float:
    """The angle the running filter reports, from a state published after now."""
    n = len(states)
    probe.wait_for(lambda: len(states) > n + 5, 10.0, "fresh controller_state")
    return states.last.phaser_angle_deg


REFUSED = [
    # (parameter, value, words expected in the reason)
    ("angle_deg", 95.0, "out of range"),
    ("angle_deg", -120.0, "out of range"),
    ("angle_deg", math.nan, "angle_deg"),
    ("angle_deg", "3.0", "type"),          # a string for a double
    ("angle_deg", 3, "type"),              # an integer for a double
    ("loop_gain", -0.5, "out of range"),
    ("order", 0, "out of range"),
    ("order", 2.5, "type"),
    ("mode", "bogus", "one of"),
    ("band_hz", [10.0, 1.0], "band_hz"),   # edges crossed
    ("band_hz", [1.0, 800.0], "band_hz"),  # above Nyquist of 1 kHz
    ("band_hz", [1.0], "elements"),
    ("band_hz", [0.1, math.inf], "band_hz"),
    ("table_angles_deg", [1.0, 2.0], "table"),  # length differs from the amplitudes
    ("table_amplitudes", [3.0, 2.0, 1.0, 0.5, 0.4, 0.3, 0.2], "increasing"),
    ("rate_hz", 500.0, "read-only"),
    ("command_min", 10.0, "command_min"),  # above command_max
    ("setpoint_min", 100.0, "setpoint_min"),  # above setpoint_max
    ("integral_leak_hz", 200.0, "integral_leak_hz"),  # a leak above the integral corner
    ("mode", "inverse_preisach", "model_file"),  # no model to invert
    ("model_file", "/nonexistent/model.json", "model_file"),
    ("notch_pole_damping", 0.01, "notch_pole_damping"),  # below the zeros' damping
    ("lag_ratio", 0.5, "out of range"),
]


@pytest.mark.parametrize("name,value,why", REFUSED,
                         ids=[f"{n}={v!r}" for n, v, _ in REFUSED])
def test_invalid_change_is_refused_and_filter_unchanged(controller, name, value, why):
    probe, states = controller
    before = probe.client.get_parameters("/controller", [name])[name]
    (result,) = probe.client.set_parameters("/controller", {name: value})
    assert not result.successful
    assert why.lower() in result.reason.lower(), result.reason
    after = probe.client.get_parameters("/controller", [name])[name]
    assert after == before or (isinstance(before, float) and math.isnan(before)
                               and math.isnan(after))
    assert _running_angle(probe, states) == pytest.approx(ANGLE, abs=1e-12)


def test_valid_change_reaches_the_running_filter(controller):
    probe, states = controller
    (result,) = probe.client.set_parameters("/controller", {"angle_deg": 3.25})
    assert result.successful, result.reason
    assert probe.client.get_parameters("/controller", ["angle_deg"])["angle_deg"] == 3.25
    # the new filter is designed in a worker process at nice 10 (seconds on a loaded
    # machine); the parameter service has answered already
    probe.wait_for(lambda: states.last.phaser_angle_deg == pytest.approx(3.25, abs=1e-12),
                   90.0, "the running angle to follow the parameter")
    (result,) = probe.client.set_parameters("/controller", {"angle_deg": ANGLE})
    assert result.successful, result.reason
    probe.wait_for(lambda: states.last.phaser_angle_deg == pytest.approx(ANGLE, abs=1e-12),
                   90.0, "the angle back at its start value")


def test_table_of_new_length_is_accepted_atomically(controller):
    probe, states = controller
    result = probe.client.set_parameters_atomically(
        "/controller", {"table_amplitudes": [0.5, 2.0, 4.0], "table_angles_deg": [1.5, 3.0, 4.0]})
    assert result.successful, result.reason
    got = probe.client.get_parameters("/controller", ["table_amplitudes", "table_angles_deg"])
    assert got == {"table_amplitudes": [0.5, 2.0, 4.0], "table_angles_deg": [1.5, 3.0, 4.0]}
    # the fixed-mode filter is rebuilt from the same angle: still running, unchanged angle
    assert _running_angle(probe, states) == pytest.approx(ANGLE, abs=1e-12)
    # half a table alone is refused, the pair stays consistent
    (result,) = probe.client.set_parameters("/controller", {"table_angles_deg": [1.0, 2.0]})
    assert not result.successful
    got = probe.client.get_parameters("/controller", ["table_angles_deg"])
    assert got["table_angles_deg"] == [1.5, 3.0, 4.0]


def test_inverse_preisach_modes_switch_live_from_a_model_file(controller, tmp_path):
    """mode inverse_preisach(_variable) with the model beside the YAML: live, and back."""
    import json

    import numpy as np

    from phaser_ros.core.inverse import GridEverett, PreisachModel

    probe, states = controller
    model = PreisachModel(GridEverett(-5.0, 5.0, np.tril(np.full((8, 8), 0.02))), 1.0)
    path = tmp_path / "act.identification.json"
    path.write_text(json.dumps({"preisach_model": model.to_dict()}))
    for mode in ("inverse_preisach", "inverse_preisach_variable"):
        result = probe.client.set_parameters_atomically(
            "/controller", {"model_file": str(path), "mode": mode})
        assert result.successful, result.reason
        probe.wait_for(lambda m=mode: states.last.mode == m, 60.0, f"{mode} running")
    (result,) = probe.client.set_parameters("/controller", {"mode": "fixed"})
    assert result.successful, result.reason
    probe.wait_for(lambda: states.last.mode == "fixed", 60.0, "fixed running again")
    assert _running_angle(probe, states) == pytest.approx(ANGLE, abs=1e-12)
    (result,) = probe.client.set_parameters("/controller", {"model_file": ""})
    assert result.successful, result.reason


def test_node_parameters_are_the_ones_a_params_file_may_hold_beside_the_design():
    """ControllerConfig.from_ros_params skips exactly the node's own parameters."""
    from phaser_ros.core.design import NODE_PARAMETER_NAMES
    from phaser_ros.nodes.controller import NODE_PARAMETERS

    assert {p.name for p in NODE_PARAMETERS} <= set(NODE_PARAMETER_NAMES)


def test_mode_switch_is_live(controller):
    probe, states = controller
    (result,) = probe.client.set_parameters("/controller", {"mode": "gain_only"})
    assert result.successful, result.reason
    probe.wait_for(lambda: states.last.mode == "gain_only" and states.last.phaser_angle_deg == 0,
                   60.0, "gain_only running")
    # the phaser on the feed-forward path only: the same live switch
    for mode in ("feedforward_variable", "feedforward_fixed"):
        (result,) = probe.client.set_parameters("/controller", {"mode": mode})
        assert result.successful, result.reason
        probe.wait_for(lambda m=mode: states.last.mode == m, 60.0, f"{mode} running")
    assert _running_angle(probe, states) == pytest.approx(ANGLE, abs=1e-12)
    (result,) = probe.client.set_parameters("/controller", {"mode": "fixed"})
    assert result.successful, result.reason
    probe.wait_for(lambda: states.last.mode == "fixed", 60.0, "fixed running again")
    assert _running_angle(probe, states) == pytest.approx(ANGLE, abs=1e-12)
