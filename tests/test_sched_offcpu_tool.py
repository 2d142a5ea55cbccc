"""Tests of ``tools/sched_offcpu.py`` on a hand-written ``perf script`` excerpt."""

from __future__ import annotations

import pytest

from conftest import load_tool


# loop thread 500 on CPU 0: asleep at 1.000 s, timer wake-up at 1.001 s, but a peer (700)
# keeps CPU 0 until 1.013 s; CPU 1 runs 600 throughout. Then 500 is preempted (R) at
# 1.0135 s by 700 again and back at 1.0145 (1 ms: under the threshold).
TRACE = """\
  500 [000]     1.000000: sched:sched_switch: prev_comm=python prev_pid=500 prev_prio=100 prev_state=S ==> next_comm=peer next_pid=700 next_prio=120
  600 [001]     1.000500: sched:sched_switch: prev_comm=swapper/1 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=dds next_pid=600 next_prio=100
  700 [000]     1.001000: sched:sched_waking: comm=python pid=500 prio=100 target_cpu=000
  700 [000]     1.013000: sched:sched_switch: prev_comm=peer prev_pid=700 prev_prio=120 prev_state=R ==> next_comm=python next_pid=500 next_prio=100
  500 [000]     1.013500: sched:sched_switch: prev_comm=python prev_pid=500 prev_prio=100 prev_state=R ==> next_comm=peer next_pid=700 next_prio=120
  600 [001]     1.014000: sched:sched_switch: prev_comm=dds prev_pid=600 prev_prio=100 prev_state=S ==> next_comm=swapper/1 next_pid=0 next_prio=120
  700 [000]     1.014500: sched:sched_switch: prev_comm=peer prev_pid=700 prev_prio=120 prev_state=R ==> next_comm=python next_pid=500 next_prio=100
garbage line that perf would not write
"""


@pytest.fixture(scope="module")
def tool():
    return load_tool("sched_offcpu")


def test_woken_loop_kept_off_the_cpu_is_split_into_slept_and_waited(tool):
    events = list(tool.parse(TRACE.splitlines()))
    assert len(events) == 7  # the garbage line is skipped
    (ev,) = tool.describe(events, tool.find_stretches(events, {"loop": 500}, 0.005))
    assert ev["thread"] == "loop" and ev["out_state"] == "S"
    assert ev["off_ms"] == pytest.approx(13.0)
    assert ev["slept_ms"] == pytest.approx(1.0) and ev["waited_ms"] == pytest.approx(12.0)
    cpu0, cpu1 = ev["cpus"]["0"], ev["cpus"]["1"]
    assert cpu0["top_ms"] == [("peer/700", pytest.approx(13.0))]
    assert cpu1["top_ms"] == [("dds/600", pytest.approx(12.5))]  # from 1.0005 on
    # CPU 0 switched nothing between 1.001 (the waking) and 1.013
    assert cpu0["longest_no_event_ms"] == pytest.approx(12.0)


def test_preemption_counts_as_waiting_and_short_stretches_are_left_out(tool):
    events = list(tool.parse(TRACE.splitlines()))
    found = tool.find_stretches(events, {"loop": 500}, 0.0005)
    assert [round(e["off_ms"], 3) for e in found] == [13.0, 1.0]
    assert found[1]["out_state"] == "R" and found[1]["slept_ms"] == 0.0
    assert found[1]["waited_ms"] == pytest.approx(1.0)


def test_cli_refuses_a_tid_without_a_name(tool, tmp_path, capsys):
    f = tmp_path / "t.txt"
    f.write_text(TRACE)
    with pytest.raises(SystemExit):
        tool.main([str(f), "--tid", "500"])
    assert "NAME=TID" in capsys.readouterr().err
    assert tool.main([str(f), "--tid", "loop=500", "--json", str(tmp_path / "o.json")]) == 0
    assert "1 stretches over 5 ms" in capsys.readouterr().out
