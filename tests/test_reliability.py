"""Reliability over real DDS: killed, restarted and signalled nodes; stale reference; soak.

Properties checked (each test fails if its behaviour regresses)
----------------------------------------------------------------
* actuator SIGKILLed: the controller commands ``safe_command`` and reports
  ``controller: feedback`` ERROR; actuator restarted: the loop closes again
  from the safe command without a jump. The controller logs each resume
  point (command in force, feedback, reference, first command): the command
  in force must be the safe one and the first command, to 1e-12, that of the
  same design re-initialized offline there (``reset(y, safe)``, ``step``);
  the recorded controller_state cycles that follow are replayed the same way
  (to 1e-9); if the probe missed the resumed cycle or the next one, the node
  is killed and restarted again, up to 3 times, and the test fails if no
  episode could be replayed. With ``feedforward_gain`` 0 and the setpoint at 0 the command
  settles far from the safe value, so a loop resuming from its old
  integrator state would differ by that much. (A bound on the command's step
  per sample is no test here: the resumed loop's own first steps are ~0.07
  for the shipped design, and a sample the probe or the actuator misses
  under load shows two of them as one.);
* no setpoint for longer than ``reference_timeout_s``: ``'safe'`` commands
  ``safe_command`` (ERROR), ``'hold'`` holds the command (WARN), both with
  ``controller_state.enabled`` false; a new setpoint closes the loop again;
* monitor SIGKILLed mid-run: the controller keeps cycling and publishing,
  its overruns do not jump;
* controller SIGKILLed: the actuator applies its ``safe_command`` after
  ``command_timeout_s`` (reported); a new controller closes the loop from it
  without a jump (its start-up resume point checked and replayed as above);
* SIGTERM: every node exits 0 with its final statistics in the log; the
  actuator's last applied command is its safe value; the discovery range the
  test set (LOCALHOST) is respected and logged (an unset range, SUBNET, is
  tested inside network namespaces: tests/test_netns.py);
* ``phaser-ros bench soak --minutes 0.2 --json``: report keys and sanity.

Event-driven: every wait is a condition with a timeout; no timing assertions.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time

import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("msg_defs.msg")

from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402

from conftest import REPO, ros_env, seen_instead  # noqa: E402
from msg_defs.msg import ControllerState, StampedScalar  # noqa: E402
from phaser_ros.core.design import ControllerConfig, make_controller  # noqa: E402
from phaser_ros.ros import defaults  # noqa: E402
from phaser_ros.ros.qos import CONTROL_QOS, SETPOINT_QOS, STATE_QOS  # noqa: E402
from phaser_ros.ros.stamps import stamp_to_ns  # noqa: E402
from phaser_ros.ros.testing import RosProbe  # noqa: E402

START_S = 90.0  # node start-up on a loaded 2-core machine (imports, discovery)
SAFE = 0.3
#: largest command change between consecutive cycles accepted as "no jump";
#: (the settled command is more than 2 JUMP from SAFE, so a stale integrator would show)
JUMP = 0.1
#: controller parameters making a bump visible: no feed-forward step, setpoint 0
BUMP_VISIBLE = {"safe_command": SAFE, "feedforward_gain": 0.0,
                "displacement_timeout_s": 0.05}


@pytest.fixture
def probe():
    p = RosProbe("test_reliability_probe")
    yield p
    p.close()


def _kill(node, sig=signal.SIGKILL) -> None:
    os.killpg(node.pid, sig)
    node.proc.wait(timeout=30)


def _outputs(states):
    """The recorded controller outputs (a callable, read when called)."""
    return lambda: [s.output for s in states.items]


def _settled_away_from_safe(states) -> bool:
    """The last 100 closed-loop cycles all more than 2 JUMP away from SAFE."""
    last = states.items[-100:]
    return len(last) == 100 and all(abs(s.output - SAFE) > 2 * JUMP for s in last)


#: resumed cycles replayed offline (consecutive controller_state messages)
REPLAYED = 20
#: restarts of the killed node tried until the probe has the resumed cycle and the next one
RESUME_ATTEMPTS = 3


def _running_config() -> ControllerConfig:
    """The controllers' design here: the node's defaults with BUMP_VISIBLE's changes.

    (Not read back with ``get_parameters``: after a controller is killed, the
    service client can wait past its timeout while the dead server is still in
    the graph.)
    """
    params = dict(defaults.CONTROLLER)
    params.update({k: v for k, v in BUMP_VISIBLE.items() if k in params})
    return ControllerConfig.from_ros_params(params)


#: the controller's log line at the end of a stale-feedback episode (repr floats)
RESUMED = re.compile(r"resumed from command (\S+) at feedback (\S+), reference (\S+): "
                     r"first command (\S+)")


def _throttled(predicate, period_s: float = 0.05):
    """``predicate`` evaluated at most every ``period_s`` (false in between).

    ``wait_for`` calls its predicate after every callback; one that reads a
    node's whole log each time slows the probe below 1 kHz, and the
    ``controller_state`` writer's history (depth 100) then overwrites the
    cycles the probe has not taken yet -- the resumed one among them.
    """
    last = [-math.inf]

    def check() -> bool:
        now = time.monotonic()
        if now - last[0] < period_s:
            return False
        last[0] = now
        return predicate()
    return check


def _resumed(probe, controller, states, n_before: int, t0_ns: int, what: str) -> bool:
    """Wait for the controller's resumption after ``t0_ns``; check it was bumpless.

    The controller logs the resume point of every stale-feedback episode
    (command in force, feedback, reference, first command; the
    ``n_before + 1``-th such line is this one): the command in force must be
    SAFE and the first command the one the running design gives after
    ``reset(feedback, SAFE)``, to 1e-12. Then the recorded controller_state
    from that cycle on (states stamped before ``t0_ns`` are a killed
    controller's, which can arrive seconds late) is replayed over the
    consecutive cycles received, up to :data:`REPLAYED` (a probe starved by
    the machine's load may miss some; the log line never is).

    Returns False, having checked the log line, if the probe missed the
    resumed cycle or the one after it (nothing to replay): the caller kills
    and restarts the node again for another episode.
    """
    def lines():
        return RESUMED.findall(controller.output())

    probe.wait_for(_throttled(lambda: len(lines()) > n_before), START_S, what)
    held, y, r, first = (float(v) for v in lines()[n_before])
    ctl = make_controller(_running_config())
    ctl.reset(y, SAFE)
    expected = ctl.step(r, y)
    print(f"{what}: resumed from {held!r} at feedback {y!r}, reference {r!r}: first command "
          f"{first!r} (replayed {expected!r})")
    assert held == SAFE, f"resumed from {held!r}, not from the safe command {SAFE}"
    assert abs(expected - first) < 1e-12, \
        f"first command {first!r} is not the controller's reset from the feedback: {expected!r}"
    probe.wait_for(lambda: len(states) and stamp_to_ns(states.last.header.stamp)
                   > time.time_ns() - 100_000_000, 10.0, "the probe up to date")
    items = [s for s in states.items if stamp_to_ns(s.header.stamp) >= t0_ns]
    k = next((i for i, s in enumerate(items) if s.output == first), None)
    if k is None:
        print(f"{what}: the probe missed the resumed cycle's state: no replay this time")
        return False
    seg = [items[k]]
    for s in items[k + 1:k + REPLAYED]:
        if s.cycle != seg[-1].cycle + 1:
            break
        seg.append(s)
    if len(seg) < 2:
        print(f"{what}: the probe missed the cycle after the resumed one: no replay this time")
        return False
    ctl.reset(y, SAFE)
    replay = [ctl.step(s.reference, s.feedback) for s in seg]
    err = max(abs(a - s.output) for a, s in zip(replay, seg))
    outputs = [s.output for s in seg]
    print(f"replayed {len(seg)} consecutive cycles: error {err:.3g}, largest step "
          f"{max(abs(b - a) for a, b in zip([SAFE] + outputs, outputs))!r}")
    assert all(s.enabled for s in seg)
    assert err < 1e-9, f"resumed commands {outputs[:5]} are not the replay's {replay[:5]}"
    return True


def _no_replay(what: str) -> None:
    pytest.fail(f"{what}: in {RESUME_ATTEMPTS} restarts the probe never received the resumed "
                "cycle and the one after it, so the resumed loop was never replayed "
                "(the probe starved by the machine's load?)")


def test_actuator_sigkill_commands_safe_and_restart_resumes_without_jump(spawn_node, probe):
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    diags = probe.diagnostics()
    actuator = spawn_node("actuator", params={"safe_command": SAFE})
    controller = spawn_node("controller", params=BUMP_VISIBLE)
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    probe.wait_for(lambda: diags.level("controller: feedback") == "OK", START_S, "feedback OK")
    probe.wait_for(lambda: _settled_away_from_safe(states), START_S,
                   seen_instead("closed loop settled away from the safe command",
                                _outputs(states), (actuator, controller)))
    _kill(actuator)
    n_kill = len(states)
    probe.wait_for(lambda: len(states) > n_kill + 100 and states.last.output == SAFE, 10.0,
                   "safe command after the actuator was killed")
    probe.wait_for(lambda: diags.level("controller: feedback") == "ERROR", 10.0,
                   "feedback ERROR after SIGKILL")
    assert int(diags.value("controller: feedback", "Stale events")) >= 1
    # every cycle after the first safe one is safe while the actuator is dead
    k_safe = next(i for i in range(n_kill, len(states)) if states.items[i].output == SAFE)
    assert all(s.output == SAFE for s in states.items[k_safe:])

    for attempt in range(1, RESUME_ATTEMPTS + 1):
        if attempt > 1:  # the probe missed the last resumption: settle, kill, restart again
            probe.wait_for(lambda: _settled_away_from_safe(states), START_S,
                           seen_instead("closed loop settled away from the safe command "
                                        "again", _outputs(states), (actuator, controller)))
            _kill(actuator)
            n_kill = len(states)
            probe.wait_for(lambda: len(states) > n_kill + 100 and states.last.output == SAFE,
                           10.0, "safe command after the actuator was killed again")
        t_restart, n_resumes = time.time_ns(), len(RESUMED.findall(controller.output()))
        actuator = spawn_node("actuator", params={"safe_command": SAFE})
        if _resumed(probe, controller, states, n_resumes, t_restart,
                    f"loop closed after the actuator's restart (attempt {attempt})"):
            break
    else:
        _no_replay("actuator restarts")
    probe.wait_for(lambda: diags.level("controller: feedback") == "OK", 10.0, "feedback OK")
    assert all(math.isfinite(s.output) for s in states.items)


def test_reference_timeout_safe_then_hold(spawn_node, probe):
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    diags = probe.diagnostics()
    pub = probe.publisher(Float64, "setpoint", SETPOINT_QOS)
    spawn_node("actuator")
    spawn_node("controller", params={"safe_command": SAFE, "reference_timeout_s": 0.3,
                                     "reference_timeout_action": "safe"})
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    # no setpoint since the start: timed out, safe value, loop open
    probe.wait_for(lambda: states.items and not states.last.enabled
                   and states.last.output == SAFE, START_S, "reference timeout at start")
    probe.wait_for(lambda: diags.level("controller: reference") == "ERROR", 10.0,
                   "reference ERROR (safe)")

    def feed_until_closed(value: float) -> None:
        def closed():
            pub.publish(Float64(data=value))
            return states.last.enabled and states.last.reference == value
        probe.wait_for(closed, 20.0, f"loop closed by setpoint {value}")

    feed_until_closed(0.5)
    probe.wait_for(lambda: diags.level("controller: reference") == "OK"
                   or not states.last.enabled, 10.0, "reference OK while fed")
    # stop publishing: the timeout opens the loop again, at the safe value
    n = len(states)
    probe.wait_for(lambda: any(not s.enabled for s in states.items[n:]), 10.0,
                   "reference timeout after the setpoints stopped")
    probe.wait_for(lambda: states.last.output == SAFE, 5.0, "safe command")
    # diagnostics come at 1 Hz: wait for the report that counts this timeout
    probe.wait_for(lambda: int(diags.value("controller: reference", "Reference timeouts")
                               or 0) >= 2, 10.0, "two timeouts counted")

    probe.client.require(probe.client.set_parameters(
        "/controller", {"reference_timeout_action": "hold"}))
    feed_until_closed(0.5)
    probe.wait_for(lambda: len([s for s in states.items[-50:] if s.enabled]) == 50, 10.0,
                   "closed loop")
    held = states.last.output
    n = len(states)
    probe.wait_for(lambda: len([s for s in states.items[n:] if not s.enabled]) > 50, 10.0,
                   "reference timeout (hold)")
    k = next(i for i in range(n, len(states)) if not states.items[i].enabled)
    opened = [s.output for s in states.items[k:] if not s.enabled]
    assert len(set(opened)) == 1, "hold must keep one command while the reference is stale"
    assert opened[0] != SAFE and abs(opened[0] - held) < JUMP
    probe.wait_for(lambda: diags.level("controller: reference") == "WARN", 10.0,
                   "reference WARN (hold)")


def test_monitor_sigkill_leaves_controller_rate_and_output_alone(spawn_node, probe):
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    diags = probe.diagnostics()
    spawn_node("actuator")
    controller = spawn_node("controller")
    monitor = spawn_node("monitor")
    probe.client.wait_for_service(Trigger, "/monitor/reset", START_S)
    probe.wait_for(lambda: diags.level("monitor: controller loop rate") is not None, START_S,
                   "monitor reporting")
    probe.wait_for(lambda: len(states) > 1000, 30.0, "1000 controller states")
    a = states.last
    probe.wait_for(lambda: states.last.cycle > a.cycle + 1000, 30.0, "1000 more cycles")
    b = states.last
    _kill(monitor)
    probe.wait_for(lambda: states.last.cycle > b.cycle + 2000, 30.0,
                   "2000 cycles after the monitor was killed")
    c = states.last
    assert controller.alive()
    before = (b.overruns - a.overruns) / (b.cycle - a.cycle)
    after = (c.overruns - b.overruns) / (c.cycle - b.cycle)
    print(f"overrun fraction {before:.4f} -> {after:.4f}")
    # a loop blocked on the dead peer misses its cycles (overruns count them): half a second
    # in these 2 s. The machine's own noise is not this test's (one CI run: 0.0000 -> 0.0260
    # with the monitor's death 2 s behind); bench/ measures the rate beside peers
    assert after - before <= 0.25, f"overrun fraction {before:.4f} -> {after:.4f}"
    assert all(math.isfinite(s.output) for s in states.items)


def test_controller_sigkill_actuator_safe_and_new_controller_resumes_without_jump(
        spawn_node, probe):
    applied = probe.record(StampedScalar, "command_applied", CONTROL_QOS,
                           transform=lambda m: m.value)
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    diags = probe.diagnostics()
    spawn_node("actuator", params={"safe_command": SAFE, "command_timeout_s": 0.1})
    first = spawn_node("controller", params=BUMP_VISIBLE)
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    probe.wait_for(lambda: _settled_away_from_safe(states), START_S,
                   "closed loop settled away from the safe command")
    _kill(first)
    n = len(applied)
    probe.wait_for(lambda: len(applied) > n + 100 and applied.items[-100:] == [SAFE] * 100,
                   10.0, "actuator at its safe command after the controller was killed")
    probe.wait_for(lambda: (diags.level("actuator: command") == "ERROR"
                            and "safe" in diags.latest["actuator: command"][1]), 10.0,
                   "actuator reports the safe command (ERROR: commands were received before)")
    assert float(diags.value("actuator: command", "Applied command")) == SAFE

    for attempt in range(1, RESUME_ATTEMPTS + 1):
        if attempt > 1:  # the probe missed the last start-up: kill this one, start another
            _kill(second)
        # The new controller closes its loop at the first displacement it receives, which can
        # be 8 ms after its loop starts -- before the probe has matched its controller_state
        # writer (measured: 3 of 3 restarts missed in one CI run). So the actuator, managed,
        # stops publishing (cleanup: unconfigured, after a tick at its safe command) until
        # the probe receives the new controller's state, then is configured and activated
        # again: it starts at its safe command, and the new loop closes from there.
        assert probe.set_state("/actuator", "deactivate") and probe.set_state("/actuator",
                                                                              "cleanup")
        t_restart = time.time_ns()
        second = spawn_node("controller", params=BUMP_VISIBLE)
        probe.wait_for(lambda: len(states) and stamp_to_ns(states.last.header.stamp)
                       >= t_restart, START_S, "the new controller's controller_state")
        assert probe.set_state("/actuator", "configure") and probe.set_state("/actuator",
                                                                             "activate")
        # its start-up episode: the actuator at SAFE, the loop closed from SAFE
        if _resumed(probe, second, states, 0, t_restart,
                    f"the new controller's loop closed (attempt {attempt})"):
            break
    else:
        _no_replay("controller restarts")


def test_sigterm_stops_every_node_cleanly_actuator_left_safe(spawn_node, probe):
    applied = probe.record(StampedScalar, "command_applied", CONTROL_QOS,
                           transform=lambda m: m.value)
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    safe = 0.2
    actuator = spawn_node("actuator", params={"safe_command": safe})
    controller = spawn_node("controller")
    monitor = spawn_node("monitor")
    probe.client.wait_for_service(Trigger, "/monitor/reset", START_S)
    probe.client.wait_for_service(Trigger, "/actuator/reset", START_S)
    probe.wait_for(lambda: len(states) > 500 and len(applied) > 500, START_S, "graph running")

    for node, stats in ((controller, "displacement->command latency"),
                        (monitor, "controller cycles not received")):
        _kill(node, signal.SIGTERM)
        assert node.proc.returncode == 0, node.output()[-2000:]
        assert stats in node.output(), node.output()[-2000:]
    assert "cycles " in controller.output() and "overruns" in controller.output()
    n = len(applied)
    probe.wait_for(lambda: len(applied) > n + 50 and applied.items[-50:] == [safe] * 50,
                   10.0, "actuator at its safe command once the controller stopped")
    _kill(actuator, signal.SIGTERM)
    out = actuator.output()
    assert actuator.proc.returncode == 0, out[-2000:]
    assert f"left at the safe command {safe:g}" in out and "cycles " in out, out[-2000:]
    assert "command timeouts" in out
    assert applied.last == safe
    # discovery: the range set by the environment respected and logged
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (set by the environment)" in out
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (set by the environment)" in \
        controller.output()


def test_bench_soak_smoke(tmp_path):
    out = tmp_path / "soak.json"
    proc = subprocess.run(
        [sys.executable, "-c", "import sys\nfrom phaser_ros.apps.bench import main\n"
         "sys.exit(main(sys.argv[1:]))", "soak", "--minutes", "0.2", "--warmup-s", "2",
         "--json", str(out)],
        env=ros_env(), cwd=str(REPO), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["crashes"] == 0
    assert report["duration_s"] > 0
    for name in ("controller", "actuator", "setpoint", "monitor"):
        node = report["nodes"][name]
        assert node["exit_code"] == 0
        assert node["rss_samples"] >= 2
        assert node["rss_first_mib"] > 0 and node["rss_last_mib"] > 0
        assert math.isfinite(node["rss_growth_mib"])
    ctl = report["nodes"]["controller"]
    assert ctl["cycles"] > 0 and ctl["overruns"] >= 0 and ctl["rejected_inputs"] == 0
    assert report["nodes"]["actuator"]["overruns"] >= 0
    assert report["setpoints_changed"] > 1
    bl = report["bare_loop"]  # the baseline beside the graph
    assert bl["windows"] >= 5 and bl["max_period_ms"] > 0.9
    assert "nice" in bl["scheduling"] or "SCHED_FIFO" in bl["scheduling"]
    lp = report["long_periods"]
    assert lp["reports"]["controller"] > 0 and lp["reports"]["actuator"] > 0
    assert len(lp["periods_ms"]) == lp["windows"]["controller"] + lp["windows"]["actuator"]


def test_soak_bare_loop_summary_keeps_the_measured_span():
    from phaser_ros.apps.bench.soak import bare_loop_summary

    result = {"scheduling": "nice -20", "cycles": 9000,
              "windows": [[1.0, 30.0], [2.0, 1.2], [3.0, 6.0], [4.0, 11.0], [5.0, 1.1],
                          [9.5, 40.0]]}
    s = bare_loop_summary(result, 1.5, 5.0)  # the start-up window and the late one are out
    assert s["windows"] == 4 and s["max_period_ms"] == 11.0
    assert s["windows_over_ms"] == {"5.0": 2, "10.0": 1}
    assert math.isnan(bare_loop_summary({}, 0.0, 1.0)["max_period_ms"])


def test_soak_long_periods_are_attributed_to_peers_steal_and_each_other():
    from phaser_ros.apps.bench.soak import long_periods

    reports = [(10.0, "controller", 900.0), (10.2, "actuator", 12000.0),
               (11.0, "controller", 6000.0), (11.3, "actuator", 5500.0),
               (20.0, "controller", 7000.0), (21.0, "actuator", 1000.0)]
    peers = [9.0, 19.0 - 3.0]  # one 2 s before the 11.0/11.3 windows, none within 2.5 s of 20
    steal = [(t, 100 + (5 if t >= 19.5 else 0)) for t in (8.0, 9.0, 10.0, 11.0, 12.0, 19.0,
                                                          20.0, 21.0)]
    lp = long_periods(reports, peers, steal, threshold_ms=5.0, lookback_s=2.5)
    assert lp["windows"] == {"controller": 2, "actuator": 2}
    assert lp["reports"] == {"controller": 3, "actuator": 3}
    assert lp["both"] == 1  # 11.0 with 11.3 (10.2 pairs with no long controller window)
    assert lp["after_peer"] == 3  # 10.2, 11.0, 11.3 follow the peer of 9.0; 20.0 none
    assert lp["with_steal"] == 1  # steal rose between 19 and 20: the window of 20.0
    assert [n for _, n, _ in lp["periods_ms"]] == ["actuator", "controller", "actuator",
                                                    "controller"]
    assert lp["periods_ms"][0] == (0.2, "actuator", 12.0)


def _publish_until_taken(probe, pub, states, value: float, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pub.publish(Float64(data=value))
        probe.spin_for(0.1)
        if states.items and states.last.reference == value:
            return
    raise AssertionError(f"setpoint {value} never reached controller_state in {timeout_s} s")


def test_setpoint_burst_with_huge_values_never_reaches_command_and_loop_keeps_rate(
        spawn_node, probe):
    """10 000 setpoints in about a second, a third of them bad (NaN, inf, 1e300, out of
    range): every command stays finite and inside the driver limits, the bad ones
    that reached the controller are counted, and the loop keeps cycling at its rate
    (counted cycles, generous bound: this is a safety check, not a benchmark)."""
    states = probe.record(ControllerState, "controller_state", STATE_QOS)
    commands = probe.record(StampedScalar, "command", CONTROL_QOS, transform=lambda m: m.value)
    pub = probe.publisher(Float64, "setpoint", SETPOINT_QOS)
    spawn_node("actuator")
    spawn_node("controller", params={"setpoint_min": -3.0, "setpoint_max": 3.0,
                                     "command_min": -5.0, "command_max": 5.0})
    probe.client.wait_for_service(SetBool, "/controller/enable", START_S)
    probe.wait_for(lambda: len(states) > 0 and pub.get_subscription_count() > 0, START_S,
                   "controller_state and the setpoint subscription")
    # end-to-end handshake: a matched publisher count does not mean the reader has
    # matched this writer yet; a setpoint seen in controller_state proves it has
    _publish_until_taken(probe, pub, states, 0.25)
    bad = (math.nan, math.inf, -math.inf, 1e300, -1e300, 3.5)
    first = states.last
    t0 = time.monotonic()
    for k in range(10_000):
        value = bad[k % len(bad)] if k % 3 == 0 else 2.0 * math.sin(k * 1e-3)
        pub.publish(Float64(data=value))
        if k % 500 == 0:
            probe.spin_for(0.001)  # keep the probe's subscriptions served
    burst_s = time.monotonic() - t0
    # depth-1 setpoints: the controller sees a subsample of the burst, which may hold no
    # bad value; one NaN on its own after the burst must be counted all the same
    probe.spin_for(0.05)
    pub.publish(Float64(data=math.nan))
    probe.wait_for(lambda: states.last.rejected_setpoints > first.rejected_setpoints, 20.0,
                   "the NaN after the burst counted")
    pub.publish(Float64(data=0.5))
    probe.wait_for(lambda: states.last.reference == 0.5, 20.0, "the last setpoint taken")
    probe.wait_for(lambda: states.last.cycle > first.cycle + 1000, 20.0, "1000 more cycles")
    last = states.last
    assert last.rejected_setpoints > first.rejected_setpoints, "no bad setpoint was counted"
    assert all(math.isfinite(u) and -5.0 <= u <= 5.0 for u in commands.items), \
        "an unbounded value reached command"
    assert all(math.isfinite(s.reference) and -3.0 <= s.reference <= 3.0
               for s in states.items), "a refused setpoint became the reference"
    # the loop kept cycling through the burst: at least a quarter of the nominal rate
    elapsed = (last.header.stamp.sec + last.header.stamp.nanosec * 1e-9) - (
        first.header.stamp.sec + first.header.stamp.nanosec * 1e-9)
    assert last.cycle - first.cycle >= 0.25 * 1000.0 * elapsed, (burst_s, elapsed)
