"""ROS-native packaging: launch by package name, complete manifest, executables, logs.

Properties checked:

* ``ros2 launch phaser_ros <file>``'s look-up (ros2launch's
  ``get_share_file_path_from_package``, re-implemented here: ros2launch is
  not a wheel) finds the launch file and the parameter files in the share
  folder of the package found through the ament index, both in a prefix laid
  out by ``tools/install_ament_layout.py`` and in the venv; the folders are
  real (``os.walk`` does not enter directory symlinks), as setup.py's
  data_files install them under colcon.
* A launch argument overrides the preset's YAML only when given.
* ``package.xml`` declares every package the Python code and the launch file
  import (an ast scan of all imports, lazy ones included), and the LICENSE
  it names is there.
* ``ros2 pkg executables phaser_ros`` (ros2pkg's look-up, re-implemented)
  lists the four nodes, not the ``phaser-ros`` tool.
* ROS logs go where the user's ``ROS_LOG_DIR`` / ``ROS_HOME`` say; the venv
  default applies only when neither is set.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import REPO, ros_env

NODES = ("actuator", "controller", "monitor", "setpoint")
#: every executable of the package: the launched nodes and the multi-channel ones
EXECUTABLES = NODES + ("multi_actuator", "multi_controller", "multi_monitor")
INSTALLER = REPO / "tools" / "install_ament_layout.py"

# rosdep keys of the non-ROS Python modules the code imports; every other
# non-stdlib import must be a ROS package of the same name.
PYTHON_KEYS = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "matplotlib": "python3-matplotlib",
    "yaml": "python3-yaml",
    "rosbags": "python3-rosbags-pip",
    "zstandard": "python3-zstandard",
    "ruamel": "python3-ruamel.yaml",
    "pyvisa": "python3-pyvisa",
    "pyvisa_py": "python3-pyvisa-py",
}


# --- look-ups re-implemented from ros2cli packages (not wheels) ----------------


def ros2launch_share_file(package: str, file_name: str) -> str:
    """ros2launch.api.get_share_file_path_from_package (Jazzy), verbatim logic."""
    from ament_index_python.packages import get_package_share_directory

    share = get_package_share_directory(package)
    matches = []
    for root, _dirs, files in os.walk(share):
        for name in files:
            if name == file_name:
                matches.append(os.path.join(root, name))
    if not matches:
        raise FileNotFoundError(
            f"file '{file_name}' was not found in the share directory of package '{package}' "
            f"which is at '{share}'")
    if len(matches) > 1:
        raise RuntimeError(f"file '{file_name}' was found more than once: {matches}")
    return matches[0]


def ros2pkg_executables(package: str) -> list[str]:
    """ros2pkg.api.get_executable_paths (what ``ros2 pkg executables`` prints)."""
    from ament_index_python.packages import get_package_prefix

    base = os.path.join(get_package_prefix(package), "lib", package)
    names = []
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        for filename in filenames:
            path = os.path.join(dirpath, filename)
            if os.access(path, os.X_OK):
                names.append(os.path.relpath(path, base))
    return sorted(names)


def _install(prefix: Path) -> str:
    done = subprocess.run([sys.executable, str(INSTALLER), "--prefix", str(prefix), "--source", str(REPO)],
                          env=ros_env(), capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


@pytest.fixture
def laid_out(tmp_path, monkeypatch):
    """A prefix laid out by the installer over an old-style one (directory symlinks, the CLI in lib)."""
    prefix = tmp_path / "prefix"
    share = prefix / "share" / "phaser_ros"
    share.mkdir(parents=True)
    for name in ("config", "launch"):
        (share / name).symlink_to(REPO / name)  # what the installer made before
    (prefix / "lib" / "phaser_ros").mkdir(parents=True)
    old_cli = prefix / "lib" / "phaser_ros" / "phaser-ros"
    old_cli.write_text("#!/bin/sh\n# made by install_ament_layout\n")
    old_cli.chmod(0o755)
    _install(prefix)
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    return prefix


# --- 1: ros2 launch phaser_ros phaser_demo.launch.py -----------------------------


def test_ros2launch_finds_launch_and_config_files_in_an_installed_prefix(laid_out):
    share = laid_out / "share" / "phaser_ros"
    for folder in ("launch", "config"):
        assert (share / folder).is_dir() and not (share / folder).is_symlink()
    launch_file = ros2launch_share_file("phaser_ros", "phaser_demo.launch.py")
    assert Path(launch_file) == share / "launch" / "phaser_demo.launch.py"
    assert Path(launch_file).resolve() == (REPO / "launch" / "phaser_demo.launch.py").resolve()
    for yaml_file in sorted((REPO / "config").glob("*.yaml")):
        found = Path(ros2launch_share_file("phaser_ros", yaml_file.name))
        assert found == share / "config" / yaml_file.name
        assert found.read_text() == yaml_file.read_text()


def test_installer_is_idempotent_and_drops_links_to_removed_files(laid_out):
    share = laid_out / "share" / "phaser_ros"
    stale = share / "config" / "gone.yaml"
    stale.symlink_to(REPO / "config" / "gone.yaml")
    before = sorted(p.relative_to(laid_out) for p in laid_out.rglob("*"))
    _install(laid_out)
    after = sorted(p.relative_to(laid_out) for p in laid_out.rglob("*"))
    assert not stale.is_symlink()
    assert after == [p for p in before if p != stale.relative_to(laid_out)]


def test_ros2launch_finds_the_launch_file_in_the_venv():
    """The venv itself (``make venv`` runs the installer): ``ros2 launch phaser_ros ...`` resolves."""
    from ament_index_python.packages import get_package_share_directory

    share = Path(get_package_share_directory("phaser_ros"))
    assert not (share / "launch").is_symlink(), f"{share / 'launch'} is a directory symlink: rerun make venv"
    found = Path(ros2launch_share_file("phaser_ros", "phaser_demo.launch.py"))
    assert found.is_file() and found.parent == share / "launch"
    assert Path(ros2launch_share_file("phaser_ros", "piezo.yaml")).parent == share / "config"


def _launch_file_names() -> set[str]:
    """Every name the launch file uses (imports, calls, attributes), by ast."""
    tree = ast.parse((REPO / "launch" / "phaser_demo.launch.py").read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name):
            names.add(node.id)
        elif isinstance(node, ast.Attribute):
            names.add(node.attr)
        elif isinstance(node, ast.alias):
            names.add(node.name)
        elif isinstance(node, ast.ImportFrom):
            names.add(node.module)
    return names


def test_launch_file_declares_the_arguments_and_walks_the_lifecycle():
    """The launch file declares launch_args.ARGUMENTS and, for lifecycle:=activate, configures
    each node and activates it on its configuring -> inactive transition (launch_ros'
    LifecycleNode, ChangeState, OnStateTransition); its docstring does not say it cannot run."""
    source = (REPO / "launch" / "phaser_demo.launch.py").read_text()
    compile(source, "phaser_demo.launch.py", "exec")
    names = _launch_file_names()
    assert {"phaser_ros.launch_args", "ARGUMENTS", "node_parameters", "DeclareLaunchArgument",
            "LifecycleNode", "ChangeState", "OnStateTransition", "RegisterEventHandler",
            "TRANSITION_CONFIGURE", "TRANSITION_ACTIVATE"} <= names, names
    assert "cannot run" not in ast.get_docstring(ast.parse(source))


def test_launch_arguments_override_the_yaml_only_when_given(laid_out):
    from ament_index_python.packages import get_package_share_directory

    from phaser_ros.core.parameters import CONFIG_MODES
    from phaser_ros.core.signals import SetpointGenerator
    from phaser_ros.launch_args import ARGUMENTS, FIXED, LIFECYCLE, NODES as LAUNCHED, \
        OVERRIDES, node_parameters

    args = {name: default for name, (default, _) in ARGUMENTS.items()}
    assert set(OVERRIDES) | {"preset", "lifecycle"} == set(args)
    assert all(args[name] == "" for name in OVERRIDES), args  # "" = not given
    assert args["lifecycle"] == "autostart" and set(LIFECYCLE) == {"autostart", "unconfigured",
                                                                   "activate"}
    # the descriptions name the code's own lists, every mode and kind
    assert all(m in ARGUMENTS["mode"][1] for m in CONFIG_MODES), ARGUMENTS["mode"][1]
    assert all(k in ARGUMENTS["kind"][1] for k in SetpointGenerator.KINDS)
    share = get_package_share_directory("phaser_ros")
    sma = os.path.join(share, "config", "sma.yaml")
    with open(sma) as fh:
        yaml_mode = yaml.safe_load(fh)["controller"]["ros__parameters"]["mode"]
    other = "fixed" if yaml_mode != "fixed" else "variable"  # a mode the file does not set

    defaults = node_parameters(share, "sma", {name: args[name] for name in OVERRIDES})
    assert set(defaults) == set(LAUNCHED) == set(NODES)
    assert FIXED == {"setpoint": {"stamped": True}}  # the demo's path: setpoint_stamped
    assert defaults["setpoint"] == [sma, {"stamped": True}]
    assert all(defaults[n] == [sma] for n in NODES if n != "setpoint"), defaults  # the file's mode

    given = node_parameters(share, "sma", {"mode": other, "kind": ""})
    assert given["controller"] == [sma, {"mode": other}]  # later entries win in launch_ros
    assert given["setpoint"] == [sma, {"stamped": True}]

    for lifecycle in ("unconfigured", "activate"):  # the nodes wait for their transitions
        managed = node_parameters(share, "sma", {}, lifecycle=lifecycle)
        assert all(managed[n][-1] == {"autostart": False} for n in NODES), managed

    with pytest.raises(ValueError, match="presets: piezo, sma"):
        node_parameters(share, "nosuch", {})
    with pytest.raises(ValueError, match="unknown launch override"):
        node_parameters(share, "piezo", {"rate_hz": "5"})
    with pytest.raises(ValueError, match="lifecycle 'later'"):
        node_parameters(share, "piezo", {}, lifecycle="later")


# --- 2: package.xml run dependencies, LICENSE -----------------------------------


def _imported_top_level_modules() -> dict[str, set[str]]:
    files = sorted((REPO / "phaser_ros").rglob("*.py")) + sorted((REPO / "launch").glob("*.py"))
    found: dict[str, set[str]] = {}
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                found.setdefault(name.split(".")[0], set()).add(str(path.relative_to(REPO)))
    return found


def test_package_xml_declares_every_imported_package():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / "package.xml"))
    declared = {d.name for d in pkg.exec_depends}
    imported = _imported_top_level_modules()
    assert {"rclpy", "geometry_msgs", "launch_ros", "numpy"} <= set(imported)  # the scan sees them
    missing = {}
    for module, files in sorted(imported.items()):
        if module in sys.stdlib_module_names or module == "phaser_ros":
            continue
        key = PYTHON_KEYS.get(module, module)  # a ROS package's module is its name
        if key not in declared:
            missing[key] = sorted(files)
    assert not missing, f"imported but not an exec_depend of package.xml: {missing}"
    unused = declared - {PYTHON_KEYS.get(m, m) for m in imported} - {"ros2launch"}
    assert not unused, f"exec_depend nothing imports: {sorted(unused)}"


def test_license_file_is_the_apache_2_text_package_xml_names():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(REPO / "package.xml"))
    assert [str(lic) for lic in pkg.licenses] == ["Apache-2.0"]
    text = (REPO / "LICENSE").read_text()
    assert text.split()[:4] == ["Apache", "License", "Version", "2.0,"]
    assert "TERMS AND CONDITIONS FOR USE, REPRODUCTION, AND DISTRIBUTION" in text
    assert "9. Accepting Warranty or Additional Liability." in text
    assert "END OF TERMS AND CONDITIONS" in text


# --- 6: ros2 pkg executables; logs ------------------------------------------------


def test_ros2_pkg_executables_lists_the_nodes_in_an_installed_prefix(laid_out):
    assert ros2pkg_executables("phaser_ros") == sorted(EXECUTABLES)


def test_ros2_pkg_executables_lists_the_nodes_in_the_venv():
    assert ros2pkg_executables("phaser_ros") == sorted(EXECUTABLES)


def _env_module_text() -> str:
    code = f"import runpy; print(runpy.run_path({str(INSTALLER)!r})['ENV_MODULE'])"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.mark.parametrize("given", [{}, {"ROS_HOME": "/elsewhere/ros"}, {"ROS_LOG_DIR": "/elsewhere/log"}])
def test_venv_start_up_defaults_ros_home_only_when_the_user_set_neither(given):
    """The start-up module the installer writes, run without site (no installed .pth first).

    Without site, ``sys.prefix`` is the base interpreter's: set it to the venv's.
    """
    env = ros_env({"ROS_HOME": None, "ROS_LOG_DIR": None, **given})
    code = (f"import sys; sys.prefix = {sys.prefix!r}\n" + _env_module_text()
            + "\nimport os; print(os.environ.get('ROS_HOME'))\n")
    done = subprocess.run([sys.executable, "-S", "-c", code], env=env, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    ros_home = done.stdout.split()[-1]
    if not given:
        assert Path(ros_home) == Path(sys.prefix) / "var" / "ros"
    elif "ROS_HOME" in given:
        assert ros_home == given["ROS_HOME"]
    else:
        assert ros_home == "None"  # ROS_LOG_DIR alone decides where logs go


def test_installed_start_up_module_is_the_installers():
    import sysconfig

    installed = Path(sysconfig.get_paths()["purelib"]) / "_phaser_ros_env.py"
    assert installed.read_text() == _env_module_text()[:-1], "stale venv start-up module: rerun make venv"


@pytest.mark.parametrize("variable", ["ROS_HOME", "ROS_LOG_DIR"])
def test_node_logs_go_where_the_user_says(tmp_path, variable):
    target = tmp_path / "user"
    env = ros_env({"ROS_HOME": None, "ROS_LOG_DIR": None, variable: str(target)})
    code = ("import rclpy\nrclpy.init()\nn = rclpy.create_node('logtest')\n"
            "n.get_logger().info('hello')\nn.destroy_node()\nrclpy.shutdown()\n")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    log_dir = target / "log" if variable == "ROS_HOME" else target
    logs = list(log_dir.glob("*.log"))
    assert logs and any("hello" in p.read_text() for p in logs), sorted(tmp_path.rglob("*"))


# --- 3: the README's colcon block, which tools/colcon_check.sh runs -------------------


def _readme_colcon_block() -> list[str]:
    """The bash block after the ``colcon-check:`` comment (as tools/colcon_check.sh extracts it)."""
    lines = (REPO / "README.md").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if "<!-- colcon-check:" in line)
    begin = next(i for i in range(start, len(lines)) if lines[i].startswith("```bash"))
    end = next(i for i in range(begin + 1, len(lines)) if lines[i].startswith("```"))
    return lines[begin + 1:end]


def test_colcon_check_runs_the_readme_block():
    script = (REPO / "tools" / "colcon_check.sh").read_text()
    assert "<!-- colcon-check:" in script and "README.md" in script
    block = _readme_colcon_block()
    assert any(line.startswith("colcon build") for line in block), block
    assert "source install/setup.bash" in block


def test_readme_workspace_has_both_packages_where_colcon_finds_them(tmp_path):
    """Run the block's lines up to the build, then colcon's discovery rule: a folder
    holding package.xml is a package and is not searched further (nested ones are ignored)."""
    if subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True).returncode:
        pytest.skip("not a git checkout: the README's git clone cannot be followed")
    block = _readme_colcon_block()
    setup = block[:next(i for i, line in enumerate(block) if "/opt/ros/" in line)]
    script = "set -e\n" + "\n".join(line.replace("<this repo>", str(REPO)) for line in setup)
    env = dict(os.environ, HOME=str(tmp_path))
    done = subprocess.run(["bash", "-c", script], env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    found = {}
    for root, dirs, files in os.walk(tmp_path / "ws" / "src"):
        if "package.xml" in files:
            found[os.path.basename(root)] = os.path.relpath(root, tmp_path / "ws" / "src")
            dirs[:] = []
    assert found == {"phaser_ros": "phaser_ros", "msg_defs": "msg_defs"}, found
