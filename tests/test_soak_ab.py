"""``bench soak --ab``: the block order and one arm's figures (pure functions, no DDS).

Properties: the blocks alternate in ABBA order (each arm gets the same
number of blocks and, over each pair of pairs, the same positions); an arm's
summary takes the longest period over its blocks and sums the skipped
cycles, stalls, peers and crashes, with skipped cycles per minute measured.
"""

from __future__ import annotations

import math

import pytest

from phaser_ros.apps.bench.soak import ab_order, ab_summary


@pytest.mark.parametrize("blocks, order", [(1, [0, 1]), (2, [0, 1, 1, 0]),
                                           (3, [0, 1, 1, 0, 0, 1]),
                                           (4, [0, 1, 1, 0, 0, 1, 1, 0])])
def test_abba_order(blocks, order):
    got = ab_order(blocks)
    assert got == order
    assert got.count(0) == got.count(1) == blocks


def _report(ctl_max, act_max, ctl_skip, act_skip, seconds=150.0, bare=5.0):
    return {"duration_s": seconds, "crashes": 0, "peers": 40,
            "max_period_ms": {"controller": ctl_max, "actuator": act_max},
            "skipped_cycles": {"controller": ctl_skip, "actuator": act_skip},
            "loop_stalls": {"controller": 1, "actuator": 0},
            "bare_loop": {"max_period_ms": bare}}


def test_arm_summary_max_and_sums():
    s = ab_summary([_report(10.0, 3.0, 100, 10), _report(7.0, 9.0, 50, 20, bare=8.0)])
    assert s["blocks"] == 2 and s["minutes"] == pytest.approx(5.0)
    assert s["controller"]["max_period_ms"] == 10.0 and s["actuator"]["max_period_ms"] == 9.0
    assert s["controller"]["max_period_ms_per_block"] == [10.0, 7.0]
    assert s["controller"]["skipped_cycles"] == 150 and s["actuator"]["skipped_cycles"] == 30
    assert s["controller"]["skipped_per_minute"] == pytest.approx(30.0)
    assert s["controller"]["loop_stalls"] == 2 and s["peers"] == 80 and s["crashes"] == 0
    assert s["bare_loop_max_ms"] == 8.0


def test_arm_summary_without_baseline():
    r = _report(1.0, 1.0, 0, 0)
    r["bare_loop"] = None
    assert math.isnan(ab_summary([r])["bare_loop_max_ms"])
