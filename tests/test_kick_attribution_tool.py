"""Tests of ``tools/kick_attribution.py``'s anomaly rules on hand-built traces."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import load_tool

MS = 1_000_000


@pytest.fixture(scope="module")
def tool():
    return load_tool("kick_attribution")


def _traces(late_tick=None, ref_shift=1, wrong_ref_tick=None):
    """Ticks 1..8 on the grid: actuator and setpoint at phase 0, controller 200 us on.

    The controller cycle of ``late_tick`` starts 1.001 ms late and runs on the next
    tick's displacement, with the reference ``ref_shift`` ticks on; the cycle of
    ``wrong_ref_tick`` runs on the previous tick's reference.
    """
    ticks = np.arange(1, 9)
    ctl_t = ticks * MS + 200_000 + 10_000
    if late_tick is not None:
        ctl_t[late_tick - 1] += 1_001_000
    cmd_ns = ctl_t + 100_000
    act = {"deadline_ns": ticks * MS, "t_ns": ticks * MS + 10_000,
           "pub_ns": ticks * MS + 50_000,
           "cmd_stamp_ns": np.concatenate(([0], cmd_ns[:-1])),
           "timed_out": np.zeros(8, dtype=int)}
    disp = act["pub_ns"].copy()
    ref = ticks * MS  # setpoint of tick k - 2, stamped for tick k
    if late_tick is not None:
        disp[late_tick - 1] = act["pub_ns"][late_tick]
        ref[late_tick - 1] = (late_tick + ref_shift) * MS
    if wrong_ref_tick is not None:
        ref[wrong_ref_tick - 1] = (wrong_ref_tick - 1) * MS
    ctl = {"deadline_ns": ticks * MS + 200_000, "t_ns": ctl_t, "disp_stamp_ns": disp,
           "fb": np.zeros(8, dtype=int), "ref_stamp_ns": ref, "cmd_ns": cmd_ns}
    sp = {"deadline_ns": ticks * MS, "stamp_ns": (ticks + 2) * MS}
    return act, ctl, sp


def test_aligned_traces_have_no_reference_anomaly(tool):
    out = tool.anomalies(*_traces())
    assert out["ref_missed"] == set() and out["fb_ahead"] == set()


def test_late_cycle_on_a_later_tick_takes_that_ticks_reference(tool):
    # the controller's reference_instant_ns: the late cycle's instant is the feedback's
    out = tool.anomalies(*_traces(late_tick=3, ref_shift=1))
    assert out["fb_ahead"] == {3} and out["ctrl_late"] == {3}
    assert out["ref_missed"] == set()


def test_late_cycle_on_its_own_ticks_reference_is_a_miss(tool):
    # the pairing before the fix: a later displacement with the cycle's own reference
    out = tool.anomalies(*_traces(late_tick=3, ref_shift=0))
    assert out["ref_missed"] == {3}


def test_on_time_cycle_on_the_previous_reference_is_a_miss(tool):
    out = tool.anomalies(*_traces(wrong_ref_tick=5))
    assert out["ref_missed"] == {5} and out["fb_ahead"] == set()
