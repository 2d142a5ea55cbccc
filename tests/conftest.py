"""Shared pytest set-up: an isolated ROS 2 graph per test session.

At import (before any test module can import rclpy) this sets, in
``os.environ``:

* ``ROS_DOMAIN_ID``: a random domain in 1..101 that no local DDS participant
  is using (probed by binding its discovery ports), so concurrent test runs
  and stray nodes on the machine do not see each other.  Set
  ``PHASER_TEST_DOMAIN_ID`` to force one.
* ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: discovery stays on this host.
* ``ROS_HOME`` (if neither it nor ``ROS_LOG_DIR`` is set): ROS logs go to
  ``<venv>/var/ros``, not ``~/.ros``.

Helpers for tests:

* :func:`ros_env` / fixture ``ros_child_env``: environment for child
  processes (keeps the ROS wheels bootstrapper's variables coherent).
* :func:`spawn_node` / fixture ``spawn_node``: start a phaser_ros node in a
  child process; every process it started is stopped at teardown.
* :class:`EmulatorProcess`: ``phaser-ros emulator`` in a process of its own,
  with its control port (faults, counters, the applied commands).
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from phaser_ros.ros import processes
from phaser_ros.ros.processes import NodeProcess, child_env, node_command, pick_domain_id, spawn

REPO = Path(__file__).resolve().parent.parent

__all__ = ["REPO", "DOMAIN_ID", "ros_env", "spawn_node", "NodeProcess", "EmulatorProcess"]

# --- session-wide ROS environment (must run before rclpy is imported) -------

def _pick_domain_id() -> int:
    """Choose this session's ROS_DOMAIN_ID (1..101, never 0)."""
    forced = os.environ.get("PHASER_TEST_DOMAIN_ID")
    if forced:
        value = int(forced)
        if not 1 <= value <= 232:
            raise ValueError(f"PHASER_TEST_DOMAIN_ID={forced!r} is outside 1..232")
        return value
    return pick_domain_id()


DOMAIN_ID = _pick_domain_id()
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_STATIC_PEERS", None)
os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; would warn
if not os.environ.get("ROS_HOME") and not os.environ.get("ROS_LOG_DIR"):
    os.environ["ROS_HOME"] = str(Path(sys.prefix) / "var" / "ros")
os.environ.setdefault("MPLCONFIGDIR", str(Path(sys.prefix) / "var" / "matplotlib"))
os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_report_header(config):  # noqa: D103 - pytest hook
    return f"ROS_DOMAIN_ID={DOMAIN_ID} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST python={sys.executable}"


# --- the `ros` marker, and CI refusing to skip the DDS tests ------------------

_ROS_ROOTS = ("rclpy", "msg_defs", "std_msgs", "std_srvs", "diagnostic_msgs", "geometry_msgs",
              "rcl_interfaces", "builtin_interfaces", "rosgraph_msgs",
              "conftest")  # a module importing conftest uses its node helpers
_ROS_FIXTURES = {"spawn_node", "ros_child_env"}


def pytest_configure(config):  # noqa: D103 - pytest hook
    config.addinivalue_line(
        "markers", "ros: runs real ROS 2 nodes / DDS (deselect with -m 'not ros')")
    config.addinivalue_line(
        "markers", "slow: a core test over ~2 s (whole designs, the full reproduction); "
                   "`make test-core` deselects it with the ros tests")
    if os.environ.get("CI"):
        # In CI a missing rclpy would make every DDS test skip and the run pass green.
        try:
            import rclpy  # noqa: F401
            import msg_defs.msg  # noqa: F401
        except ImportError as exc:
            raise pytest.UsageError(
                f"CI is set but the ROS 2 layer does not import ({exc}); the DDS tests "
                "would all be skipped. Run `make venv` first.") from exc


def _imports_ros(module, _cache: dict = {}) -> bool:  # noqa: B006 - per-session cache
    """True if the test module holds anything of the ROS layer (rclpy, message
    packages, phaser_ros.nodes / phaser_ros.ros) or of the node helpers."""
    key = module.__name__
    if key not in _cache:
        def from_ros(value) -> bool:
            if isinstance(value, type(os)):
                name = value.__name__
            else:
                name = getattr(value, "__module__", None) or ""
            return (name.split(".")[0] in _ROS_ROOTS
                    or name.startswith(("phaser_ros.nodes", "phaser_ros.ros"))
                    or value is ros_env or value is spawn_node)
        _cache[key] = any(from_ros(v) for v in list(vars(module).values()))
    return _cache[key]


def pytest_collection_modifyitems(config, items):  # noqa: D103 - pytest hook
    """Mark ``ros`` every test of a module that uses the ROS layer or starts nodes
    through the fixtures, so ``-m 'not ros'`` runs the numerical core alone."""
    for item in items:
        module = getattr(item, "module", None)
        uses_ros = bool(_ROS_FIXTURES & set(getattr(item, "fixturenames", ())))
        if not uses_ros and module is not None:
            uses_ros = _imports_ros(module)
        if uses_ros:
            item.add_marker(pytest.mark.ros)


# --- tools/ scripts ---------------------------------------------------------


def seen_instead(what: str, values, nodes=()):
    """A wait's timeout message (``GraphClient.wait_for``'s callable ``what``): how many
    values the probe recorded, the last five, and each node's last output lines."""
    def text() -> str:
        tails = "".join(f"; {n.name}{'' if n.alive() else ' (exited)'}: "
                        f"{' | '.join(n.output().splitlines()[-4:])}" for n in nodes)
        last = [round(v, 4) for v in values()[-5:]]
        return f"{what} ({len(values())} recorded, the last {last}{tails})"
    return text


def load_tool(name: str):
    """Import ``tools/<name>.py`` (scripts, not a package) as a module for its tests."""
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# --- child processes ---------------------------------------------------------


def ros_env(extra: dict[str, str] | None = None, **overrides: str) -> dict[str, str]:
    """Return an environment for a child process on this session's ROS graph.

    The ROS wheels' bootstrapper re-execs python with ``LD_LIBRARY_PATH`` set
    and marks it with ``_ROS_WHEELS_BOOTSTRAP_COMPLETE``; a child inheriting
    the mark without the library path cannot import rclpy.  The result keeps
    both when the library path belongs to this venv, and drops both otherwise
    (the child's own bootstrapper then recomputes them).

    Parameters
    ----------
    extra, **overrides : str
        Variables to set (a value of ``None`` in ``extra`` removes one).

    Returns
    -------
    dict
        A copy of ``os.environ`` with ROS_DOMAIN_ID, discovery range and
        PYTHONUNBUFFERED=1 set.
    """
    changes = dict(extra or {})
    changes.update(overrides)
    return child_env(DOMAIN_ID, changes)


_LOG_DIR = [None]  # set per session by the fixture below


def spawn_node(
    name: str,
    *ros_args: str,
    params: dict | None = None,
    env: dict[str, str] | None = None,
    executable: bool = False,
    log_dir: Path | None = None,
    registry: list | None = None,
) -> NodeProcess:
    """Start node ``name`` in a child process on this session's ROS graph.

    Parameters
    ----------
    name : str
        Node module under ``phaser_ros.nodes`` (``'controller'``,
        ``'actuator'``, ``'monitor'``, ``'setpoint'``).
    *ros_args : str
        Arguments after ``--ros-args`` (e.g. ``'-r', '__node:=ctl'``,
        ``'-p', 'rate_hz:=500.0'``).
    params : dict, optional
        Parameters, passed as ``-p key:=value`` (bool as ``true/false``).
    env : dict, optional
        Child environment; default :func:`ros_env()`.
    executable : bool
        Run the installed ``<venv>/lib/phaser_ros/<name>`` (what ``ros2 run``
        starts) instead of ``sys.executable -c 'from phaser_ros.nodes.<name>
        import main; main()'``.
    log_dir : pathlib.Path, optional
        Where the output file goes (default: a per-session temp dir).
    registry : list, optional
        Appended with the NodeProcess (the fixture uses it for teardown).

    Returns
    -------
    NodeProcess
    """
    cmd = node_command(name, processes.ros_args(params, *ros_args), executable=executable)
    if log_dir is None:
        log_dir = _LOG_DIR[0] or Path(os.environ.get("TMPDIR", "/tmp"))
    node = spawn(name, cmd, ros_env() if env is None else env,
                 log_dir / f"{name}-{time.monotonic_ns()}.log", cwd=str(REPO))
    if registry is not None:
        registry.append(node)
    return node


@pytest.fixture(scope="session")
def ros_domain_id() -> int:
    """This session's ROS_DOMAIN_ID."""
    return DOMAIN_ID


@pytest.fixture
def ros_child_env():
    """Return :func:`ros_env` (call it: ``ros_child_env(FOO='1')``)."""
    return ros_env


@pytest.fixture(scope="session")
def _node_log_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("node-logs")
    _LOG_DIR[0] = path
    return path


@pytest.fixture(name="spawn_node")
def spawn_node_fixture(_node_log_dir):
    """Start node processes; stop all of them (SIGINT, then SIGKILL) at teardown.

    Usage: ``node = spawn_node('controller', '-p', 'rate_hz:=500.0')``; same
    arguments as :func:`spawn_node`.  On test failure the output of each node
    is printed.
    """
    started: list[NodeProcess] = []

    def _spawn(name: str, *ros_args: str, **kwargs) -> NodeProcess:
        kwargs.setdefault("log_dir", _node_log_dir)
        return spawn_node(name, *ros_args, registry=started, **kwargs)

    yield _spawn
    for node in reversed(started):
        code = node.stop()
        sys.stdout.write(f"\n--- {node!r} exit {code}; output:\n{node.output()[-4000:]}\n")


# --- the instrument emulator ----------------------------------------------------



#: a lab's own driver, registered in the phaser_ros.drivers entry-point group by
#: :func:`install_labstage_plugin` (the plug-in tests of both actuator nodes)
LABSTAGE_PLUGIN = '''
from phaser_ros.drivers import Driver, DriverParam, Sample


class LabStage(Driver):
    """A lab's own driver: a linear stage, displacement = gain * command."""

    name = "labstage"
    PARAMETERS = (DriverParam("gain", 1.0, "displacement per command unit"),)

    def exchange(self, command):
        return Sample(command, self.params["gain"] * command)

    def status(self):
        return {"Driver": "labstage", "Gain": self.params["gain"]}
'''


def install_labstage_plugin(directory: Path) -> Path:
    """Write the ``labstage`` driver module and its dist-info (entry point
    ``phaser_ros.drivers: labstage``) into ``directory``; put it on a child's PYTHONPATH."""
    (directory / "labstage.py").write_text(LABSTAGE_PLUGIN)
    dist = directory / "labstage-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: labstage\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[phaser_ros.drivers]\nlabstage = labstage:LabStage\n")
    return directory


class EmulatorProcess:
    """``phaser-ros emulator`` in a process of its own (nice -20, its own session, as a user runs it)."""

    def __init__(self, env: dict, rate_hz: float = 1000.0) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "phaser_ros.emulator.cli", "--port", "0", "--no-pty",
             "--preset", "piezo", "--rate-hz", f"{rate_hz:g}", "--stats"],
            stdout=subprocess.PIPE, text=True, env=env, start_new_session=True)
        first = self.proc.stdout.readline().split()
        assert first[:2] == ["emulator:", "instrument"], first
        self.resource, self.control_port = first[2], int(first[4])

    def control(self, line: str) -> str:
        with socket.create_connection(("127.0.0.1", self.control_port), timeout=30) as c:
            c.sendall((line + "\n").encode())
            return c.makefile().readline().strip()

    def stats(self) -> dict:
        return json.loads(self.control("stats?"))

    def applied_since(self, t0: float) -> list[tuple[float, float]]:
        return [tuple(r) for r in json.loads(self.control(f"history? {t0}"))]

    def close(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.communicate()
        return self.proc.returncode
