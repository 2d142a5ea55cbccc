"""The msg_defs interfaces say what the fields mean (``ros2 interface show`` prints these comments).

Checked on the .msg sources with rosidl's own parser: every float field
states its unit, identifiers named in ControllerState's comments exist
(fields, controller parameters or modes), ``mode`` lists every mode the
controller accepts, ``rejected_setpoints`` names both causes
it counts, ``compute_time_us`` says it is the previous cycle's, and
StampedScalar does not promise SI units the values do not have.
"""

from __future__ import annotations

import re

import pytest

from conftest import REPO

UNITS = ("units", "degrees", "seconds", "microseconds", "dimensionless")
EXTRA_WORDS = {"control_msgs"}  # a package name


def _spec(name):
    from rosidl_adapter.parser import parse_message_file

    return parse_message_file("msg_defs", str(REPO / "msg_defs" / "msg" / f"{name}.msg"))


def _comment(entity) -> str:
    return " ".join(entity.annotations.get("comment", []))


@pytest.mark.parametrize("name", ["StampedScalar", "ControllerState", "HysteresisMetrics",
                                  "ChannelValues"])
def test_every_float_field_states_its_unit(name):
    spec = _spec(name)
    header = _comment(spec)
    missing = []
    for field in spec.fields:
        if field.type.type != "float64":
            continue
        text = _comment(field) or header  # StampedScalar's single value: the message comment
        if not any(unit in text for unit in UNITS):
            missing.append(field.name)
    assert not missing, f"{name}: no unit stated for {missing}"


def test_controller_state_names_only_real_fields_and_parameters():
    from phaser_ros.core.parameters import CONFIG_MODES
    from phaser_ros.nodes.controller import PARAMETERS

    spec = _spec("ControllerState")
    known = ({f.name for f in spec.fields} | {p.name for p in PARAMETERS} | set(CONFIG_MODES)
             | EXTRA_WORDS)
    text = " ".join([_comment(spec)] + [_comment(f) for f in spec.fields])
    words = set(re.findall(r"\b[a-z][a-z0-9]*(?:_[a-z0-9]+)+\b", text))
    assert words - known == set(), f"comments name what is neither a field nor a parameter: {words - known}"
    fields = {f.name: _comment(f) for f in spec.fields}
    assert "command_min" in fields["saturated"] and "command_max" in fields["saturated"]
    rejected = fields["rejected_setpoints"]
    assert "NaN" in rejected and "setpoint_min" in rejected and "setpoint_max" in rejected
    assert "previous" in fields["compute_time_us"].lower()
    listed = re.findall(r"'([a-z_]+)'", fields["mode"])
    assert listed == list(CONFIG_MODES), f"the mode comment lists {listed}, the modes are {CONFIG_MODES}"


def test_stamped_scalar_does_not_promise_si_units():
    text = _comment(_spec("StampedScalar"))
    assert "SI units" not in text and "SI is not implied" in text
    assert "normalised" in text
