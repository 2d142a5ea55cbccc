"""Real time under real use, over real DDS: peers that come and go, stalled controllers.

Properties checked (each test fails if its behaviour regresses)
----------------------------------------------------------------
* twelve peers that leave abruptly -- a process that publishes one setpoint
  and ``os._exit``s, one that reads a controller parameter and ``os._exit``s,
  one that subscribes ``command`` and ``controller_state`` and is killed with
  SIGKILL, four of each -- do not stall the controller's or the actuator's
  loop: no loop stall of 250 ms or more reported by either node -- with Fast
  DDS's shared-memory transport such peers cost stalls of ~333 ms (port
  health check, eProsima/Fast-DDS issue 6535; two in twelve peers here) --,
  no command timeout and no safe command at the actuator; and the peers
  really talked to the nodes (setpoints counted, parameter read, messages
  received). The longest controller period and the stalls over 50 ms (a
  loaded 2-core machine can cause a few of some tens of ms) are printed; the
  <= 10 ms target is a benchmark figure (``phaser-ros bench soak`` with peer
  churn), not a timed assertion here;
* a controller frozen (SIGSTOP) for 0.25 s, less than the actuator's
  ``command_timeout_s`` (0.5 s): the actuator holds the last command (no safe
  command, no jump beyond the command's own change), the controller logs the
  stall at WARN with its length and its next loop-timing report is ERROR;
  frozen for 1 s: the actuator applies its safe command and, when commands
  return, logs the episode at WARN with its length and reports ERROR once;
* on the same graph, the *actuator* frozen for 0.25 s (its displacement stale
  for longer than the controller's ``displacement_timeout_s`` 0.05 s, shorter
  than that plus ``stale_hold_s`` 0.5 s): the controller holds its command
  (never the safe command), so the actuator resumes at the command it last
  applied (no jump beyond the command's own change), and the controller logs
  the stale episode at WARN with its length; frozen for 1 s (a dead
  actuator): the controller commands its safe command and logs that.

* the transports the user's settings give, with LOCALHOST (the test session's
  range): nothing else set, or ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` (with which
  rmw_fastrtps used to map shared memory again: the 333 ms stalls came back),
  the node maps no Fast DDS shared-memory segment and ``<node>: runtime`` is
  OK; with ``FASTDDS_BUILTIN_TRANSPORTS=SHM`` (the user asks for shared
  memory) the segments are mapped, and the node's log (WARN) and
  ``/diagnostics`` (WARN) say plainly that an abrupt peer can stall it
  ~333 ms. (The timed figure, max loop periods beside CLI use per
  combination, is ``phaser-ros bench stall``.) And the setpoint generator,
  not a loop node, keeps nice 0 and normal scheduling;

Event-driven: every wait is a condition with a timeout; the only durations
the test sets are the freezes, with >= 0.25 s of margin to the thresholds.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from std_srvs.srv import SetBool  # noqa: E402

from conftest import REPO, ros_env, seen_instead  # noqa: E402
from msg_defs.msg import ControllerState, StampedScalar  # noqa: E402
from phaser_ros.ros.qos import CONTROL_QOS, STATE_QOS  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

START_S = 90.0  # node start-up on a loaded 2-core machine
#: a loop stall this long or longer fails the peers test (the health-check wait is 333 ms)
STALL_MS = 250.0

#: the three kinds of abrupt peers (the issue's script, a parameter read, a SIGKILLed
#: subscriber): the same code as the soak's peer churn
from phaser_ros.apps.bench.soak import PEER_CODE, PEER_KINDS, peer_ok  # noqa: E402


@pytest.fixture
def probe():
    p = RosProbe("test_realtime_probe")
    yield p
    p.close()


def _value(diags, name: str, key: str) -> float:
    v = diags.value(name, key)
    assert v is not None, f"{name!r} has no {key!r}: {diags.latest.get(name)}"
    return float(v)


def _peer(kind: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", PEER_CODE[kind]], env=ros_env(),
                            cwd=str(REPO), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


#: the loop nodes' nice value when PHASER_ROS_NICE is unset
DEFAULT_NICE = -20


def _expected_nice() -> int:
    """The nice value a process started here can take on the way to DEFAULT_NICE (all of it as
    root / with CAP_SYS_NICE, an RLIMIT_NICE limit's floor, else 0)."""
    code = ("import os, resource\n"
            f"try: os.setpriority(os.PRIO_PROCESS, 0, {DEFAULT_NICE})\n"
            "except PermissionError:\n"
            "    f = 20 - resource.getrlimit(resource.RLIMIT_NICE)[0]\n"
            f"    if f < os.getpriority(os.PRIO_PROCESS, 0): os.setpriority(os.PRIO_PROCESS, 0, "
            f"max(f, {DEFAULT_NICE}))\n"
            "print(os.getpriority(os.PRIO_PROCESS, 0))")
    return int(subprocess.run([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                              capture_output=True, text=True, check=True).stdout)


def _scheduling(pid: int) -> dict[str, object]:
    """Nice value of the main thread, the loop thread (the one with the 100 us EEVDF slice)
    and the middleware's threads (``dds.*``) of process ``pid``; its autogroup line."""
    main = loop = None
    dds = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                nice = int(f.read().rsplit(")", 1)[1].split()[16])  # field 19
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                comm = f.read().strip()
            with open(f"/proc/{pid}/task/{tid}/sched") as f:
                sliced = any(line.startswith("se.slice") and line.split()[-1] == "100000"
                             for line in f)
        except (OSError, IndexError, ValueError):
            continue  # a thread that just ended
        if int(tid) == pid:
            main = nice
        elif comm.startswith("dds."):  # (one started from the loop thread inherits its slice)
            dds.append(nice)
        elif sliced:
            loop = nice
    try:
        with open(f"/proc/{pid}/autogroup") as f:
            group = f.read().strip()
    except OSError:
        group = ""
    return {"main": main, "loop": loop, "dds": sorted(set(dds)), "autogroup": group}


def test_peers_leaving_abruptly_do_not_stall_the_loops(spawn_node, probe):
    diags = probe.diagnostics()
    states = probe.record(ControllerState, "controller_state", STATE_QOS,
                          transform=lambda m: m.cycle_period_us)
    actuator = spawn_node("actuator")
    controller = spawn_node("controller")
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    probe.wait_for(lambda: len(states) > 1000
                   and diags.value("actuator: loop timing", "Stalls total") is not None
                   and diags.value("controller: loop timing", "Stalls total") is not None
                   and diags.level("controller: feedback") == "OK", START_S, "loop running")
    # the loop nodes' weight (PHASER_ROS_NICE, default -20): without it a neighbour starting
    # up keeps the normally scheduled loops runnable but off the CPU for tens of ms (the
    # scheduler trace in docs/benchmarks.md); spawn() gives each node a session of its own,
    # so with scheduler autogroups the node's autogroup carries the weight
    want = _expected_nice()
    with open("/proc/sys/kernel/sched_autogroup_enabled") as f:
        autogroups = f.read().strip() == "1"
    for node in (actuator, controller):
        got = _scheduling(node.pid)
        # (the loop thread is found by its EEVDF slice: kernels before 6.12 show none)
        loop_ok = got["loop"] == want or (got["loop"] is None and "EEVDF slice 100 us"
                                          not in node.output())
        assert got["main"] == want and loop_ok and got["dds"] == [want], \
            (node.name, got, node.output()[-2000:])
        if autogroups:
            assert got["autogroup"].endswith(f"nice {want}"), (node.name, got)
        said = ("process scheduling: SCHED_OTHER nice -20;" if want == DEFAULT_NICE
                else f"nice -20 refused, RLIMIT_NICE allows nice {want}" if want < 0
                else "nice -20 refused")
        assert said in node.output(), node.output()[-2000:]
    before = {
        "ctl_stalls": _value(diags, "controller: loop timing", "Stalls total"),
        "act_stalls": _value(diags, "actuator: loop timing", "Stalls total"),
        "self_stalls": _value(diags, "controller: feedback", "Loop stalls longer than the timeout"),
        "timeouts": _value(diags, "actuator: command", "Command timeouts"),
        "setpoints": _value(diags, "controller: reference", "Setpoints received"),
    }
    n0 = len(states)
    n_hist = len(diags.history)
    outputs = []
    for i in range(12):  # one after the other: each reuses the participant id of the last
        kind = PEER_KINDS[i % 3]
        proc = _peer(kind)
        deadline = time.monotonic() + 60.0
        while proc.poll() is None and time.monotonic() < deadline:
            probe.spin_for(0.05)
        out = proc.communicate(timeout=10)[0]
        outputs.append((kind, proc.returncode, out))
        assert peer_ok(kind, proc.returncode, out), f"peer {i} {kind}: {out[-2000:]}"
    # two more diagnostics reports after the last peer left: every stall that ended is in them
    probe.spin_for(0.5)
    reports = len(diags.history)
    probe.wait_for(lambda: len(diags.history) > reports + 2 * len(diags.latest), 10.0,
                   "two more diagnostics rounds")
    after = {
        "ctl_stalls": _value(diags, "controller: loop timing", "Stalls total"),
        "act_stalls": _value(diags, "actuator: loop timing", "Stalls total"),
        "self_stalls": _value(diags, "controller: feedback", "Loop stalls longer than the timeout"),
        "timeouts": _value(diags, "actuator: command", "Command timeouts"),
        "setpoints": _value(diags, "controller: reference", "Setpoints received"),
    }
    periods = states.items[n0:]
    print(f"\n12 abrupt peers: controller max period {max(periods) / 1e3:.1f} ms over "
          f"{len(periods)} cycles; counters before {before}, after {after}")
    # stalls reported since the peers started (each loop-timing ERROR names its longest)
    stalls_ms = [float(msg.split("longest ")[1].split(" ms")[0])
                 for name, level, msg in diags.history[n_hist:]
                 if name.endswith("loop timing") and "loop stalled" in msg]
    print(f"loop stalls > 50 ms reported meanwhile: {stalls_ms}")
    assert after["setpoints"] - before["setpoints"] == 4, (before, after)
    # the shared-memory health check costs >= 333 ms per stall; a loaded 2-core machine can
    # add a scheduling stall of some tens of ms (a benchmark figure, not asserted here)
    assert all(ms < STALL_MS for ms in stalls_ms), (stalls_ms, before, after)
    assert after["timeouts"] == before["timeouts"], (before, after)
    assert _value(diags, "actuator: command",
                  "Safe-command episodes after the first command") == 0
    assert diags.level("actuator: command") == "OK"


def _freeze(node, seconds: float, probe) -> None:
    """SIGSTOP ``node`` for ``seconds``; the probe keeps receiving meanwhile."""
    os.killpg(node.pid, signal.SIGSTOP)
    try:
        probe.spin_for(seconds)
    finally:
        os.killpg(node.pid, signal.SIGCONT)


def test_frozen_controller_held_by_the_actuator_then_safe_when_dead(spawn_node, probe):
    safe = 0.3
    applied = probe.record(StampedScalar, "command_applied", CONTROL_QOS,
                           transform=lambda m: m.value)
    commands = probe.record(StampedScalar, "command", CONTROL_QOS, transform=lambda m: m.value)
    diags = probe.diagnostics()
    actuator = spawn_node("actuator", params={"safe_command": safe})
    controller = spawn_node("controller", params={"feedforward_gain": 0.0,
                                                  "safe_command": safe})
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    probe.wait_for(lambda: len(applied) > 200 and all(abs(u - safe) > 0.2
                                                      for u in applied.items[-100:]),
                   START_S, seen_instead("closed loop settled away from the safe command",
                                         lambda: applied.items, (actuator, controller)))
    probe.wait_for(lambda: diags.level("actuator: command") == "OK", 10.0, "command OK")
    n = len(applied)
    step_before = max(abs(b - a) for a, b in zip(applied.items[n - 100:n],
                                                  applied.items[n - 99:n]))
    _freeze(controller, 0.25, probe)  # < command_timeout_s 0.5 s: a stall, not a dead controller
    probe.wait_for(lambda: "loop stalled" in controller.output(), 10.0, "stall logged")
    line = next(x for x in controller.output().splitlines() if "loop stalled" in x)
    assert "WARN" in line, line
    ms = float(line.split("lasted ")[1].split(" ms")[0])
    assert ms >= 250.0, line
    probe.wait_for(lambda: diags.level("controller: loop timing") == "ERROR"
                   and "loop stalled" in diags.latest["controller: loop timing"][1], 10.0,
                   "controller loop timing ERROR after the stall")
    probe.wait_for(lambda: len(applied) > n + 500, 10.0, "commands after the stall")
    held = applied.items[n:]
    assert safe not in held, "the actuator applied its safe command during a 0.25 s stall"
    jump = max(abs(b - a) for a, b in zip(held, held[1:]))
    assert jump <= max(3 * step_before, 0.05), (jump, step_before)
    assert _value(diags, "actuator: command",
                  "Safe-command episodes after the first command") == 0
    probe.wait_for(lambda: diags.level("controller: loop timing") != "ERROR", 10.0,
                   "loop timing no longer ERROR once the stall is reported")

    _freeze(controller, 1.0, probe)  # > command_timeout_s: the actuator goes safe
    probe.wait_for(lambda: "safe command 0.3 was applied for" in actuator.output(), 10.0,
                   "safe-command episode logged when it ended")
    line = next(x for x in actuator.output().splitlines() if "was applied for" in x)
    assert "WARN" in line, line
    assert 0.3 <= float(line.split("applied for ")[1].split(" s")[0]) <= 1.0, line
    probe.wait_for(lambda: diags.level("actuator: command") == "ERROR"
                   and "was applied for" in diags.latest["actuator: command"][1], 10.0,
                   "actuator command ERROR after the episode")
    assert _value(diags, "actuator: command",
                  "Safe-command episodes after the first command") == 1
    probe.wait_for(lambda: diags.level("actuator: command") == "OK", 10.0,
                   "command OK again after one report")

    # the actuator frozen 0.25 s: the controller holds, the actuator resumes where it was
    probe.wait_for(lambda: len(applied) > 300 and all(abs(u - safe) > 0.2
                                                      for u in applied.items[-100:]),
                   START_S, "closed loop settled again away from the safe command")
    n, m = len(applied), len(commands)
    step_before = max(abs(b - a) for a, b in zip(applied.items[n - 100:n],
                                                  applied.items[n - 99:n]))
    _freeze(actuator, 0.25, probe)
    probe.wait_for(lambda: "displacement was stale for" in controller.output(), 10.0,
                   "stale episode logged by the controller")
    line = next(x for x in controller.output().splitlines() if "displacement was stale" in x)
    assert "WARN" in line and "no safe command" in line, line
    assert 0.15 <= float(line.split("stale for ")[1].split(" s")[0]) < 0.5, line
    probe.wait_for(lambda: len(applied) > n + 500, 10.0, "plant stepped after the freeze")
    assert safe not in commands.items[m:], "the controller commanded safe for a 0.25 s stall"
    seg = applied.items[n - 1:]
    assert safe not in seg, "the actuator applied the safe command after a 0.25 s stall"
    jump = max(abs(b - a) for a, b in zip(seg, seg[1:]))
    assert jump <= max(3 * step_before, 0.05), (jump, step_before)
    probe.wait_for(lambda: diags.value("controller: feedback", "Stale events") not in (None, "0"),
                   10.0, "stale episode in the controller's diagnostics")
    assert _value(diags, "controller: feedback", "Stale episodes that went safe") == 0

    m = len(commands)
    _freeze(actuator, 1.0, probe)  # > displacement_timeout_s + stale_hold_s: dead, safe
    probe.wait_for(lambda: "then the safe command" in controller.output(), 10.0,
                   "stale episode that went safe logged")
    assert safe in commands.items[m:]
    probe.wait_for(lambda: diags.value("controller: feedback",
                                       "Stale episodes that went safe") == "1", 10.0,
                   "the safe episode counted in the controller's diagnostics")


def test_parameter_change_designed_off_the_loop_then_swapped_bumplessly(spawn_node, probe):
    """``order`` 12 answers at once (the design runs in a worker process), no loop stall,
    the new controller swaps in without a command jump; a design that fails in the worker
    (a 3-tap Hilbert phaser cannot meet the band) is reported and the parameters revert."""
    applied = probe.record(StampedScalar, "command", CONTROL_QOS, transform=lambda m: m.value)
    diags = probe.diagnostics()
    spawn_node("actuator")
    controller = spawn_node("controller", params={"mode": "fixed"})
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    probe.wait_for(lambda: len(applied) > 500
                   and diags.value("controller: loop timing", "Stalls total") is not None
                   and diags.level("controller: feedback") == "OK", START_S, "loop running")
    # 500 closed-loop commands before the change: step_before is the settled loop's
    n0 = len(applied)
    probe.wait_for(lambda: len(applied) > n0 + 500, 20.0, "500 closed-loop commands")
    stalls = _value(diags, "controller: loop timing", "Stalls total")
    n = len(applied)
    step_before = max(abs(b - a) for a, b in zip(applied.items[n - 300:n],
                                                  applied.items[n - 299:n]))
    t0 = time.monotonic()
    (result,) = probe.client.set_parameters("/controller", {"order": 12}, timeout_s=5.0)
    answered_s = time.monotonic() - t0
    assert result.successful, result.reason
    probe.wait_for(lambda: "in force: designed in" in controller.output(), 120.0,
                   "order-12 controller designed and swapped in")
    line = next(x for x in controller.output().splitlines() if "in force: designed in" in x)
    print(f"\norder 12: parameter service answered in {answered_s * 1e3:.0f} ms; {line}")
    probe.wait_for(lambda: len(applied) > n + 2000, 20.0, "commands after the swap")
    seg = applied.items[n:]
    jump = max(abs(b - a) for a, b in zip(seg, seg[1:]))
    assert jump <= max(3 * step_before, 0.05), (jump, step_before)
    reports = len(diags.history)
    probe.wait_for(lambda: len(diags.history) > reports + 2 * len(diags.latest), 10.0,
                   "two more diagnostics rounds")
    assert _value(diags, "controller: loop timing", "Stalls total") == stalls

    result = probe.client.set_parameters_atomically(
        "/controller", {"mode": "hilbert", "hilbert_numtaps": 3}, timeout_s=5.0)
    assert result.successful, result.reason  # valid on its face; the design fails
    probe.wait_for(lambda: "failed" in controller.output(), 120.0, "failed design logged")
    line = next(x for x in controller.output().splitlines() if "design for parameters" in x)
    assert "ERROR" in line and "reverted" in line, line
    probe.wait_for(lambda: probe.client.get_parameters(
        "/controller", ["mode", "hilbert_numtaps", "order"]) ==
        {"mode": "fixed", "hilbert_numtaps": 0, "order": 12}, 10.0, "parameters reverted")
    probe.wait_for(lambda: diags.level("controller: mode") == "ERROR"
                   and "failed" in diags.latest["controller: mode"][1], 10.0,
                   "mode ERROR after the failed design")


@pytest.mark.parametrize("transports, shm", [(None, False), ("UDPv4", False), ("SHM", True)],
                         ids=["nothing-else-set", "UDPv4", "SHM"])
def test_shared_memory_off_or_the_stall_risk_said_plainly(spawn_node, probe, transports, shm):
    from phaser_ros.ros.runtime import shared_memory_segments

    diags = probe.diagnostics()
    actuator = spawn_node("actuator", env=ros_env(FASTDDS_BUILTIN_TRANSPORTS=transports))
    # this actuator's (another graph's node of the same name on the domain would not match)
    probe.wait_for(lambda: diags.value("actuator: runtime", "Process id") == str(actuator.pid),
                   START_S, "the actuator's runtime diagnostics")
    level, message, values = diags.latest["actuator: runtime"]
    segments = shared_memory_segments(actuator.pid)
    out = actuator.output()
    assert values["Discovery range"] == "LOCALHOST", values
    if shm:
        assert segments and level == "WARN", (segments, level, message)
        assert "FASTDDS_BUILTIN_TRANSPORTS=SHM keeps Fast DDS's shared-memory transport" \
            in message and "~333 ms" in message, message
        line = next(x for x in out.splitlines() if "ROS_AUTOMATIC_DISCOVERY_RANGE" in x)
        assert line.startswith("[WARN]") and "~333 ms" in line, line
    else:
        assert segments == [] and level == "OK", (segments, level, message)
        assert values["Fast DDS profile"] == "fastdds_localhost.xml", values
        assert values["Shared-memory segments mapped"] == "0", values
        line = next(x for x in out.splitlines() if "ROS_AUTOMATIC_DISCOVERY_RANGE" in x)
        assert line.startswith("[INFO]") and "no shared memory" in line, line


def test_the_setpoint_generator_is_not_reniced(spawn_node, probe):
    diags = probe.diagnostics()
    setpoint = spawn_node("setpoint")
    probe.wait_for(lambda: diags.value("setpoint: loop timing", "Stalls total") is not None,
                   START_S, "the setpoint loop running")
    probe.wait_for(lambda: "loop thread scheduling" in setpoint.output(), 10.0,
                   "the loop's scheduling logged")
    got = _scheduling(setpoint.pid)
    mine = os.getpriority(os.PRIO_PROCESS, 0)  # what a child inherits (0 unless run niced)
    assert got["main"] == mine and got["dds"] == [mine], got
    assert got["loop"] in (mine, None), got  # None: a kernel without EEVDF slices
    out = setpoint.output()
    assert "process scheduling" not in out, out[-2000:]
    assert "loop thread scheduling: normal scheduling (rt_priority 0)" in out, out[-2000:]
