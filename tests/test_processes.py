"""Children started by :func:`phaser_ros.ros.processes.spawn` die with their parent.

Property checked: a parent process (not this test: a separate interpreter,
so that it can be killed) spawns a child and is then killed with SIGKILL or
SIGTERM -- as a test run or a benchmark stopped by its user or by CI. The
child, in a session of its own and so out of reach of signals sent to the
parent's process group, must be gone within 30 s (it gets SIGTERM from the
kernel, ``PR_SET_PDEATHSIG``). One case runs a real node (the actuator) and
checks it shut down cleanly on that SIGTERM (its final statistics logged).
No timing assertion: the 30 s are a timeout, a live child after them fails.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from conftest import ros_env

PARENT = textwrap.dedent("""
    import sys, time
    from phaser_ros.ros.processes import node_command, spawn
    kind, log = sys.argv[1], sys.argv[2]
    cmd = (node_command("actuator") if kind == "node"
           else [sys.executable, "-c", "import time; time.sleep(600)"])
    child = spawn(kind, cmd, dict(__import__("os").environ), log)
    print(child.pid, flush=True)
    time.sleep(600)
""")


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.05)


def _gone(pid: int) -> bool:
    """True once ``pid`` has exited (no process, or a zombie no one has reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except (FileNotFoundError, ProcessLookupError):
        return True
    return stat[stat.rindex(")") + 2] == "Z"


def _start_parent(kind: str, log):
    parent = subprocess.Popen([sys.executable, "-c", PARENT, kind, str(log)], env=ros_env(),
                              stdout=subprocess.PIPE, text=True)
    line = parent.stdout.readline().strip()
    assert line.isdigit(), f"the parent did not start its child: {line!r}"
    return parent, int(line)


def _check_child_dies_with(parent, child: int, sig: int) -> None:
    assert not _gone(child), "the child exited on its own before the parent was killed"
    try:
        parent.send_signal(sig)
        assert parent.wait(timeout=30) == -sig
        try:
            _wait(lambda: _gone(child), 30.0, "the child's exit")
        except TimeoutError:
            pytest.fail(f"child {child} still runs 30 s after its parent got signal {sig}")
    finally:
        if not _gone(child):
            os.kill(child, signal.SIGKILL)
        if parent.poll() is None:
            parent.kill()
            parent.wait()


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_a_child_dies_when_its_parent_is_killed(tmp_path, sig):
    parent, child = _start_parent("sleep", tmp_path / "child.log")
    _check_child_dies_with(parent, child, sig)


@pytest.mark.timeout(180)
def test_a_node_shuts_down_cleanly_when_its_parent_is_killed(tmp_path):
    """The actuator node, its parent SIGKILLed: it gets SIGTERM and logs its final statistics."""
    log = tmp_path / "actuator.log"
    parent, child = _start_parent("node", log)
    try:
        # the node is up once its loop runs (logged); a SIGTERM before rclpy.init proves less
        _wait(lambda: "scheduling" in log.read_text(errors="replace") or _gone(child), 120.0,
              "the actuator's loop running")
    except BaseException:
        parent.kill()
        parent.wait()
        if not _gone(child):
            os.kill(child, signal.SIGKILL)
        raise
    _check_child_dies_with(parent, child, signal.SIGKILL)
    text = log.read_text(errors="replace")
    assert "cycles" in text and "Hz" in text, f"no final statistics in the node's log:\n{text[-2000:]}"


def test_split_ros_args_keeps_everything_from_ros_args_on():
    from phaser_ros.ros.processes import ros_args, split_ros_args

    tail = ros_args({"rate_hz": 1000.0, "start_enabled": False}, "-r", "__node:=ctl")
    assert split_ros_args(["bag", "--rate", "2", *tail]) == (["bag", "--rate", "2"], tail)
    assert split_ros_args(("bag",)) == (["bag"], [])
