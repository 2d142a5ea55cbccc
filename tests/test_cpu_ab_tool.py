"""Tests of ``tools/controller_cpu_ab.py``'s variant parsing (the runs themselves are a tool)."""

from __future__ import annotations

import pytest

from conftest import load_tool



@pytest.fixture(scope="module")
def tool():
    return load_tool("controller_cpu_ab")


def test_variant_parses_numbers_and_words(tool):
    assert tool.parse_variant("") == {}
    assert tool.parse_variant("loop_cpu:=1 mode:=fixed") == {"loop_cpu": 1, "mode": "fixed"}
    assert isinstance(tool.parse_variant("loop_cpu:=1")["loop_cpu"], int)  # not -p ...:=1.0
    assert tool.parse_variant("phase_us:=650.0") == {"phase_us": 650.0}


@pytest.mark.parametrize("bad", ["loop_cpu=1", ":=3", "phase_us"])
def test_variant_refuses_items_without_name_and_value(tool, bad):
    with pytest.raises(ValueError, match="NAME:=VALUE"):
        tool.parse_variant(bad)
