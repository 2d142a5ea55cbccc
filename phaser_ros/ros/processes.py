"""Node processes for the demo, the benchmarks and the tests: a private graph, start, stop.

* :func:`pick_domain_id` -- a ``ROS_DOMAIN_ID`` no local participant uses;
* :func:`child_env` -- the environment of a node process: a domain,
  localhost discovery, unbuffered output, and the ROS wheels bootstrapper's
  variables kept coherent;
* :func:`spawn` / :class:`NodeProcess` -- a child in its own process group,
  its output in a file, stopped with SIGINT (rclpy's clean shutdown, the
  loop summary) and SIGKILL after a timeout; on Linux it gets SIGTERM when
  its parent dies (``PR_SET_PDEATHSIG``), so a test run or a benchmark
  killed with SIGTERM or SIGKILL leaves no node running;
* :func:`ros_args` / :func:`split_ros_args` -- a ``--ros-args`` tail built
  from parameters, and split off a command line (the bag commands);
* :func:`node_command` -- what runs a phaser_ros node (``python -c`` or the
  installed ``lib/phaser_ros/<name>`` that ``ros2 run`` starts).

Imports no ROS package: the test session picks its domain with it before
rclpy is imported.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import random
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path
from typing import Sequence

__all__ = [
    "BOOTSTRAP_FLAG",
    "domain_in_use",
    "pick_domain_id",
    "child_env",
    "ros_args",
    "split_ros_args",
    "node_command",
    "NodeProcess",
    "spawn",
]

#: set by the ROS wheels' bootstrapper once it has re-exec'd python with LD_LIBRARY_PATH
BOOTSTRAP_FLAG = "_ROS_WHEELS_BOOTSTRAP_COMPLETE"


def domain_in_use(domain_id: int) -> bool:
    """Return True if a local DDS participant holds ``domain_id``'s discovery ports.

    RTPS well-known ports (spec 9.6.1.1, PB=7400, DG=250): multicast
    discovery ``7400 + 250 d`` and participant 0's unicast discovery
    ``7410 + 250 d``.  Fast DDS binds both on 0.0.0.0; a bind without
    SO_REUSEADDR fails while they are held.
    """
    for port in (7400 + 250 * domain_id, 7410 + 250 * domain_id):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(("0.0.0.0", port))
        except OSError:
            return True
        finally:
            sock.close()
    return False


def pick_domain_id(rng: random.Random | None = None) -> int:
    """A random ``ROS_DOMAIN_ID`` in 1..101 (never 0) whose discovery ports are free here.

    Tries 40 random domains; if all are busy, returns the first (the caller's
    graph then shares a domain, which localhost discovery keeps on this host).
    """
    rng = rng or random.Random()  # seeded from the OS: differs between runs
    candidates = rng.sample(range(1, 102), 101)
    for domain_id in candidates[:40]:
        if not domain_in_use(domain_id):
            return domain_id
    return candidates[0]


def child_env(domain_id: int | None = None, extra: dict[str, str | None] | None = None,
              base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment for a node process.

    Parameters
    ----------
    domain_id : int, optional
        Put the child on this domain, with ``ROS_AUTOMATIC_DISCOVERY_RANGE=
        LOCALHOST`` and no ``ROS_STATIC_PEERS`` (a private graph: benchmarks,
        tests).  None: keep the base environment's ``ROS_DOMAIN_ID`` and
        discovery range (a random free domain and LOCALHOST where unset: the
        demo, which a user may run on their own graph).
    extra : dict, optional
        Variables to set afterwards (a value of None removes one).
    base : dict, optional
        Environment to start from (default ``os.environ``).

    Returns
    -------
    dict
        The environment, with ``PYTHONUNBUFFERED=1``, without the deprecated
        ``ROS_LOCALHOST_ONLY``, and with the bootstrapper's flag and
        ``LD_LIBRARY_PATH`` both kept (the path holds this venv's libraries) or both
        dropped (the child's bootstrapper then recomputes them: a child with
        the flag but another library path cannot import rclpy).
    """
    env = dict(os.environ if base is None else base)
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(int(domain_id))
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env.pop("ROS_STATIC_PEERS", None)
    else:
        env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        if not env.get("ROS_DOMAIN_ID"):
            env["ROS_DOMAIN_ID"] = str(pick_domain_id())
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy: warns
    env["PYTHONUNBUFFERED"] = "1"
    for key, value in (extra or {}).items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = str(value)
    prefix = str(Path(sys.prefix))
    parts = env.get("LD_LIBRARY_PATH", "").split(os.pathsep)
    ours = any(p == prefix or p.startswith(prefix + os.sep) for p in parts)
    if env.get(BOOTSTRAP_FLAG) and not ours:
        env.pop(BOOTSTRAP_FLAG, None)
        env.pop("LD_LIBRARY_PATH", None)
    return env


def ros_args(params: dict | None = None, *extra: str) -> list[str]:
    """``['--ros-args', *extra, '-p', 'k:=v', ...]`` (bool as true/false); [] if nothing to pass."""
    out = list(extra)
    for key, value in (params or {}).items():
        if isinstance(value, bool):
            value = "true" if value else "false"
        out += ["-p", f"{key}:={value}"]
    return ["--ros-args", *out] if out else []


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """``(own arguments, ['--ros-args', ...])``: rclpy parses everything from ``--ros-args`` on."""
    argv = list(argv)
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        return argv[:i], argv[i:]
    return argv, []


def node_command(name: str, args: Sequence[str] = (), executable: bool = False) -> list[str]:
    """The command line running phaser_ros node ``name`` with ``args``.

    ``executable``: the installed ``<venv>/lib/phaser_ros/<name>`` (what
    ``ros2 run`` starts); else ``python -c 'from phaser_ros.nodes.<name> import
    main; ...'`` with this interpreter.
    """
    if not name.replace("_", "").isalnum():
        raise ValueError(f"node name {name!r} is not a plain module name")
    if executable:
        return [str(Path(sys.prefix) / "lib" / "phaser_ros" / name), *args]
    code = f"import sys\nfrom phaser_ros.nodes.{name} import main\nsys.exit(main(sys.argv))\n"
    return [sys.executable, "-c", code, *args]


class NodeProcess:
    """A child process in its own process group, its output captured to a file.

    Attributes
    ----------
    name : str
        What it is (a node name, 'baseline', a peer ...).
    proc : subprocess.Popen
    log_path : pathlib.Path
        File receiving the child's stdout and stderr.
    """

    def __init__(self, name: str, proc: subprocess.Popen, log_path: Path) -> None:
        self.name = name
        self.proc = proc
        self.log_path = Path(log_path)
        self._interrupted = False

    @property
    def pid(self) -> int:
        """Process id of the child."""
        return self.proc.pid

    def alive(self) -> bool:
        """Return True while the child runs."""
        return self.proc.poll() is None

    def output(self) -> str:
        """Everything the child printed so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def interrupt(self) -> None:
        """SIGINT to its process group without waiting (stop several children at once);
        a later :meth:`stop` waits for that clean shutdown instead of signalling again."""
        if self.proc.poll() is None and not self._interrupted:
            self._interrupted = True
            try:
                os.killpg(self.proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGINT to its process group (clean shutdown), then SIGKILL; return the exit code.

        Returns
        -------
        int
            The child's exit code (negative: killed by that signal).
        """
        self.interrupt()  # one SIGINT only: a second one during the clean shutdown kills it
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        return self.proc.wait(timeout=timeout_s)

    def __repr__(self) -> str:
        return f"NodeProcess({self.name!r}, pid={self.proc.pid}, returncode={self.proc.returncode})"


#: prctl(2) option: the signal a process gets when its parent thread ends
_PR_SET_PDEATHSIG = 1


def _libc_prctl():
    """libc's ``prctl``, looked up once here (not in the forked child), or None off Linux."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _libc_prctl()


def _die_with(parent_pid: int):
    """A ``preexec_fn``: SIGTERM to this child when its parent dies (and now if it already has).

    Runs in the forked child before ``exec``: only a C call and system calls,
    no import and no lock. The setting survives the ``exec`` of the node's
    interpreter (not of a set-user-ID binary). The SIGTERM lets a node shut
    down as on ``kill``: the actuator applies its safe command.
    """
    def preexec() -> None:
        if _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            return  # the child runs on as before; nothing can be reported from here
        if os.getppid() != parent_pid:  # the parent died before prctl: no signal will come
            os.kill(os.getpid(), signal.SIGTERM)
    return preexec


def spawn(name: str, cmd: Sequence[str], env: dict[str, str], log_path: Path,
          cwd: str | None = None) -> NodeProcess:
    """Start ``cmd`` as a :class:`NodeProcess` (own session; stdin closed; output to ``log_path``).

    Called from the main thread on Linux, the child gets SIGTERM when this
    process dies, however it dies (``PR_SET_PDEATHSIG``): a test run stopped
    with SIGTERM leaves no node behind. The kernel sends that signal when the
    *thread* that started the child ends, so a child started from another
    thread does not get it (it would be stopped when that thread returns).
    """
    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    preexec = None
    if _PRCTL is not None and threading.current_thread() is threading.main_thread():
        preexec = _die_with(os.getpid())
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(list(cmd), env=env, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, cwd=cwd, start_new_session=True,
                                preexec_fn=preexec)
    return NodeProcess(name, proc, log_path)
