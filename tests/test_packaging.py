"""Packaging: msg_defs messages, the ament index and ``ros2 run`` resolution.

Properties checked:

* ``msg_defs.msg`` imports from the venv (built by ``make venv``), each
  message has exactly the contracted fields and types, and round-trips
  through CDR serialization (its type-support libraries load).
* The ament index on ``AMENT_PREFIX_PATH`` (set by the venv's .pth, no
  sourcing) knows ``msg_defs`` and ``phaser_ros``; ``ros2 run phaser_ros
  <exe>``'s look-up (re-implemented here from ros2run, which is not a wheel)
  finds an executable ``lib/phaser_ros/<exe>`` for every node, and each
  console script's entry point imports.
* Each node executable starts (stays up or exits 0) and stops cleanly on
  SIGINT.
* The ament_python layout colcon relies on: ``setup.py install`` honours
  setup.cfg (node scripts in ``lib/phaser_ros``, the ``phaser-ros`` tool in
  ``bin``) and installs the data files; ``tools/install_ament_layout.py``
  lays out the same share tree.
"""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import pytest

from conftest import REPO, ros_env

NODES = ("actuator", "controller", "monitor", "setpoint", "multi_actuator", "multi_controller",
         "multi_monitor")
READY_MARK = "ROS_AUTOMATIC_DISCOVERY_RANGE="  # logged by every node once constructed
EXECUTABLES = NODES  # in lib/phaser_ros; the phaser-ros tool is in bin/

HEADER = "std_msgs/Header"
EXPECTED_FIELDS = {
    "StampedScalar": {"header": HEADER, "value": "double"},
    "ChannelValues": {"header": HEADER, "values": "sequence<double>"},
    "ControllerState": {
        "header": HEADER,
        "reference": "double",
        "feedback": "double",
        "error": "double",
        "output": "double",
        "phaser_angle_deg": "double",
        "magnitude": "double",
        "saturated": "boolean",
        "enabled": "boolean",
        "mode": "string",
        "cycle": "uint64",
        "cycle_period_us": "double",
        "compute_time_us": "double",
        "period_error_us": "double",
        "overruns": "uint64",
        "latency_us": "double",
        "rejected_setpoints": "uint32",
    },
    "HysteresisMetrics": {
        "header": HEADER,
        "loop_index": "uint32",
        "arc_length": "double",
        "average_measure": "double",
        "average_measure_normalized": "double",
        "amplitude": "double",
        "output_peak_to_peak": "double",
        "period_s": "double",
        "lag_deg": "double",
        "input_topic": "string",
        "output_topic": "string",
    },
}


# --- msg_defs -----------------------------------------------------------------


def test_msg_defs_imports_from_the_venv_not_the_source_tree():
    import msg_defs.msg

    site = Path(sys.prefix).resolve()
    assert Path(msg_defs.msg.__file__).resolve().is_relative_to(site), msg_defs.msg.__file__


@pytest.mark.parametrize("name", sorted(EXPECTED_FIELDS))
def test_msg_defs_fields_are_the_contracted_ones(name):
    import msg_defs.msg

    cls = getattr(msg_defs.msg, name)
    assert cls.get_fields_and_field_types() == EXPECTED_FIELDS[name]


@pytest.mark.parametrize("name", sorted(EXPECTED_FIELDS))
def test_msg_defs_round_trip_through_cdr(name):
    """Serialization loads the C type support: a broken build fails here."""
    from rclpy.serialization import deserialize_message, serialize_message

    import msg_defs.msg

    cls = getattr(msg_defs.msg, name)
    msg = cls()
    msg.header.stamp.sec = 12
    msg.header.stamp.nanosec = 345
    msg.header.frame_id = "bench"
    for field, kind in EXPECTED_FIELDS[name].items():
        if kind == "double":
            setattr(msg, field, 0.125)
        elif kind.startswith("uint"):
            setattr(msg, field, 7)
        elif kind == "boolean":
            setattr(msg, field, True)
        elif kind == "string":
            setattr(msg, field, "variable")
        elif kind == "sequence<double>":
            setattr(msg, field, [0.125, -2.5, 3.0])
    back = deserialize_message(serialize_message(msg), cls)
    assert back == msg


def test_switch_channels_service_fields_are_the_contracted_ones():
    """msg_defs/srv/SwitchChannels (multi_controller's ~/switch_channels): two name lists in,
    ros2_control's switch_controller shape; success and a message out."""
    from msg_defs.srv import SwitchChannels

    assert SwitchChannels.Request.get_fields_and_field_types() == {
        "enable": "sequence<string>", "disable": "sequence<string>"}
    assert SwitchChannels.Response.get_fields_and_field_types() == {
        "success": "boolean", "message": "string"}


def test_ament_index_knows_msg_defs():
    from ament_index_python.packages import get_package_share_directory
    from ament_index_python.resources import get_resource

    content, prefix = get_resource("rosidl_interfaces", "msg_defs")
    interfaces = set(content.split())
    for name in EXPECTED_FIELDS:
        assert f"msg/{name}.msg" in interfaces
    assert "srv/SwitchChannels.srv" in interfaces
    assert Path(prefix).resolve() == Path(sys.prefix).resolve()
    share = Path(get_package_share_directory("msg_defs"))
    assert (share / "package.xml").is_file()
    assert (share / "msg" / "ControllerState.msg").is_file()


# --- ament index / ros2 run ---------------------------------------------------


def _ros2run_executable_paths(package: str) -> list[str]:
    """ros2pkg.api.get_executable_paths (Jazzy; what `ros2 run` uses), not available as a wheel."""
    from ament_index_python.packages import get_package_prefix

    base = os.path.join(get_package_prefix(package), "lib", package)
    paths = []
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for filename in sorted(filenames):
            path = os.path.join(dirpath, filename)
            if os.access(path, os.X_OK):
                paths.append(path)
    return paths


def test_ament_prefix_path_includes_the_venv_without_sourcing():
    parts = os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
    assert sys.prefix in parts


def test_venv_keeps_ros_logs_and_matplotlib_cache_inside_it():
    code = "import os; print(os.environ['ROS_HOME']); print(os.environ['MPLCONFIGDIR'])"
    env = ros_env({"ROS_HOME": None, "ROS_LOG_DIR": None, "MPLCONFIGDIR": None})
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    for line in done.stdout.split():
        assert Path(line).is_relative_to(sys.prefix), line


def test_console_scripts_are_the_contracted_ones():
    eps = {ep.name: ep.value for ep in metadata.distribution("phaser_ros").entry_points
           if ep.group == "console_scripts"}
    expected = {"phaser-ros": "phaser_ros.cli:main"}
    expected.update({n: f"phaser_ros.nodes.{n}:main" for n in NODES})
    assert eps == expected


@pytest.mark.parametrize("exe", EXECUTABLES)
def test_ros2_run_resolves_executable(exe):
    from ament_index_python.packages import get_package_prefix

    assert Path(get_package_prefix("phaser_ros")).resolve() == Path(sys.prefix).resolve()
    matches = [p for p in _ros2run_executable_paths("phaser_ros") if os.path.basename(p) == exe]
    assert len(matches) == 1, matches
    path = Path(matches[0])
    assert path.is_file()
    shebang = path.read_text().splitlines()[0]
    assert shebang.startswith("#!")
    interpreter = Path(shebang[2:].strip())
    assert interpreter.is_file() and os.access(interpreter, os.X_OK), shebang


def test_share_directory_has_package_xml_and_config():
    from ament_index_python.packages import get_package_share_directory

    share = Path(get_package_share_directory("phaser_ros"))
    assert (share / "package.xml").is_file()
    assert (share / "config").is_dir() and not (share / "config").is_symlink()
    for yaml_file in sorted((REPO / "config").glob("*.yaml")):
        assert (share / "config" / yaml_file.name).read_text() == yaml_file.read_text()


def test_every_entry_point_imports_in_a_child_process():
    """Import each console script's target with the interpreter ros2 run would use."""
    eps = [ep for ep in metadata.distribution("phaser_ros").entry_points
           if ep.group == "console_scripts"]
    code = (
        "import importlib, sys\n"
        "for spec in sys.argv[1:]:\n"
        "    mod, _, attr = spec.partition(':')\n"
        "    fn = getattr(importlib.import_module(mod), attr)\n"
        "    assert callable(fn), spec\n"
        "print('ok')\n"
    )
    interpreter = Path(sys.prefix) / "bin" / "python"
    done = subprocess.run([str(interpreter), "-c", code, *[ep.value for ep in eps]],
                          env=ros_env(), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_phaser_ros_command_runs_from_bin():
    exe = Path(sys.prefix) / "bin" / "phaser-ros"
    done = subprocess.run([str(exe), "--help"], env=ros_env(), capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "usage" in done.stdout.lower()


def test_child_env_keeps_bootstrap_variables_together():
    env = ros_env()
    assert ("_ROS_WHEELS_BOOTSTRAP_COMPLETE" in env) == ("LD_LIBRARY_PATH" in env)
    broken = ros_env(LD_LIBRARY_PATH=None)
    assert "_ROS_WHEELS_BOOTSTRAP_COMPLETE" not in broken and "LD_LIBRARY_PATH" not in broken
    code = "import rclpy, msg_defs.msg; print('ok')"
    for child_env in (env, broken):
        done = subprocess.run([sys.executable, "-c", code], env=child_env,
                              capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr


def test_node_executables_start_and_stop_on_sigint(spawn_node):
    """Run what ``ros2 run phaser_ros <node>`` runs; all four at once to save time.

    Each must still be running after the start-up window (or have exited 0),
    print no traceback, and exit 0 on SIGINT (Jazzy main shape: catch
    KeyboardInterrupt, destroy the node, try_shutdown).
    """
    nodes = [spawn_node(name, "-r", f"__node:=pkgtest_{name}", executable=True) for name in NODES]
    # SIGINT only once every node is up: each logs its discovery line after
    # construction (on a loaded CI machine importing scipy alone took > 3 s,
    # and a Ctrl-C during imports is Python's KeyboardInterrupt, not ours).
    deadline = time.monotonic() + 90.0
    while time.monotonic() < deadline:
        if any(not n.alive() and n.proc.returncode != 0 for n in nodes):
            break
        if all(not n.alive() or READY_MARK in n.output() for n in nodes):
            break
        time.sleep(0.1)
    not_ready = [n.name for n in nodes if n.alive() and READY_MARK not in n.output()]
    assert not not_ready, f"not started within 90 s: {not_ready}"
    time.sleep(1.0)  # a second of running (timers, spin) before the stop
    problems = []
    for node in nodes:
        if not node.alive() and node.proc.returncode != 0:
            problems.append(f"{node.name} exited {node.proc.returncode}:\n{node.output()[-2000:]}")
    for node in nodes:
        code = node.stop(timeout_s=10.0)
        if code != 0:
            problems.append(f"{node.name} exit code after SIGINT {code}:\n{node.output()[-2000:]}")
        elif "Traceback" in node.output():
            problems.append(f"{node.name} printed a traceback:\n{node.output()[-2000:]}")
    assert not problems, "\n\n".join(problems)


# --- ament_python layout for colcon --------------------------------------------


def test_package_xml_declares_ament_python_and_run_dependencies():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / "package.xml"))
    assert pkg.package_format == 3
    assert pkg.name == "phaser_ros"
    assert pkg.get_build_type() == "ament_python"
    run = {d.name for d in pkg.exec_depends}
    assert {"rclpy", "std_msgs", "std_srvs", "diagnostic_msgs", "msg_defs"} <= run

    msgs = parse_package(str(REPO / "msg_defs" / "package.xml"))
    assert msgs.name == "msg_defs"
    assert msgs.get_build_type() == "ament_cmake"
    assert "rosidl_interface_packages" in {g.name for g in msgs.member_of_groups}


def test_setup_cfg_sends_scripts_to_lib_package():
    cfg = configparser.ConfigParser()
    cfg.read(REPO / "setup.cfg")
    assert cfg["develop"]["script_dir"] == "$base/lib/phaser_ros"
    assert cfg["install"]["install_scripts"] == "$base/lib/phaser_ros"


def test_setuptools_install_gives_the_colcon_layout(tmp_path):
    """``setup.py install`` (what colcon's ament_python build runs) in a copy of the tree."""
    src = tmp_path / "src"
    src.mkdir()
    for item in ("setup.py", "setup.cfg", "package.xml", "resource", "phaser_ros", "config", "launch"):
        path = REPO / item
        if path.is_dir():
            shutil.copytree(path, src / item, ignore=shutil.ignore_patterns("__pycache__"))
        elif path.exists():
            shutil.copy2(path, src / item)
    prefix = tmp_path / "install"
    env = ros_env(PYTHONWARNINGS="ignore")
    done = subprocess.run(
        [sys.executable, "setup.py", "-q", "build", "--build-base", str(tmp_path / "build"),
         "install", "--prefix", str(prefix), "--record", str(tmp_path / "record.txt"),
         "--single-version-externally-managed"],
        cwd=src, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    lib = prefix / "lib" / "phaser_ros"
    assert sorted(p.name for p in lib.iterdir()) == sorted(NODES)
    for exe in NODES:
        assert os.access(lib / exe, os.X_OK), exe
    assert sorted(p.name for p in (prefix / "bin").iterdir()) == ["phaser-ros"]
    assert os.access(prefix / "bin" / "phaser-ros", os.X_OK)
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "phaser_ros").is_file()
    assert (prefix / "share" / "phaser_ros" / "package.xml").is_file()
    for yaml_file in sorted((REPO / "config").glob("*.yaml")):
        assert (prefix / "share" / "phaser_ros" / "config" / yaml_file.name).is_file()
    site = prefix / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    assert (site / "phaser_ros" / "__init__.py").is_file()

    # the pip venv's layout (tools/install_ament_layout.py) has the same share tree
    venv_like = tmp_path / "ament_layout"
    done = subprocess.run([sys.executable, str(REPO / "tools" / "install_ament_layout.py"),
                           "--prefix", str(venv_like), "--source", str(REPO)],
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr

    def tree(root):
        return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())

    assert tree(venv_like / "share") == tree(prefix / "share")
    assert tree(venv_like / "lib" / "phaser_ros") == tree(lib)


def test_parameter_table_is_the_generated_one():
    """docs/parameters.md's table is what tools/param_table.py prints from the nodes' declarations
    (which come from phaser_ros.core.parameters for the controller's design)."""
    done = subprocess.run([sys.executable, str(REPO / "tools" / "param_table.py")], env=ros_env(),
                          capture_output=True, text=True, timeout=120, cwd=str(REPO))
    assert done.returncode == 0, done.stderr
    table = (REPO / "docs" / "parameters.md").read_text(encoding="utf-8")
    assert done.stdout.strip() in table, "docs/parameters.md is stale: paste the output " \
        "of `.venv/bin/python tools/param_table.py`"
    # every node, the multi-channel ones with their per-channel and driver parameters
    for row in ("| actuator | `driver` |", "| controller | `loop_gain` |",
                "| multi_actuator | `channels` |", "| multi_actuator | `<channel>.driver` |",
                "| multi_actuator | `<channel>.visa.resource` |",
                "| multi_controller | `<channel>.loop_gain` |",
                "| multi_controller | `feedback_wait_us` |"):
        assert row in table, row
