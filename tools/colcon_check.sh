#!/usr/bin/env bash
# Check the ROS-install path: a colcon build of msg_defs + phaser_ros in a
# temporary workspace, the way a user with ROS 2 Jazzy would build it, with the
# venv's ROS wheels standing in for /opt/ros/jazzy.  Then check that the
# install space resolves as `ros2 run phaser_ros <exe>` would and that
# msg_defs imports from it.
#
# Usage: tools/colcon_check.sh   (or `make colcon-check`; needs `make venv` first)
# Env:   VENV (default <repo>/.venv), KEEP=1 keeps the workspace.
#
# colcon lives in <repo>/build/colcon-venv (made once); the workspace is a
# mktemp dir with copies of the sources (colcon writes egg-info into sources).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${VENV:-$root/.venv}
cvenv=$root/build/colcon-venv
export PIP_CACHE_DIR=${PIP_CACHE_DIR:-$root/.cache/pip}
export PIP_DISABLE_PIP_VERSION_CHECK=1
unset _ROS_WHEELS_BOOTSTRAP_COMPLETE PYTHONPATH CMAKE_PREFIX_PATH COLCON_PREFIX_PATH LD_LIBRARY_PATH

if [[ ! -x $cvenv/bin/colcon ]] || [[ $root/requirements-colcon.txt -nt $cvenv/bin/colcon ]]; then
  python=$(readlink -f "$venv/bin/python")  # the same base CPython 3.11
  "$python" -m venv "$cvenv"
  "$cvenv/bin/python" -m pip install -q -r "$root/requirements-colcon.txt" \
    2> >(grep -v 'is ignored: it is neither a file nor a directory' >&2 || true)
  touch "$cvenv/bin/colcon"
fi

ws=$(mktemp -d "${TMPDIR:-/tmp}/phaser_ros-colcon.XXXXXX")
if [[ ${KEEP:-0} != 1 ]]; then trap 'rm -rf "$ws"' EXIT; fi
mkdir -p "$ws/src/phaser_ros"
for item in setup.py setup.cfg package.xml resource phaser_ros config launch; do
  if [[ -e $root/$item ]]; then cp -r "$root/$item" "$ws/src/phaser_ros/"; fi
done
cp -r "$root/msg_defs" "$ws/src/msg_defs"
find "$ws/src" -name __pycache__ -prune -exec rm -rf {} +

cd "$ws"
export COLCON_HOME=$ws/.colcon AMENT_PREFIX_PATH=$venv CMAKE_PREFIX_PATH=$venv
"$venv/bin/python" "$root/tools/fix_cmake_paths.py" >/dev/null
start=$SECONDS
# colcon runs under the venv's python (colcon's own packages on PYTHONPATH for
# this command only), so setup.py installs scripts whose shebang is the venv's
# python, which has rclpy: as /usr/bin/python3 would on a ROS install.
colcon_site=$("$cvenv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
if ! PYTHONPATH=$colcon_site "$venv/bin/python" -c \
    'import sys; from colcon_core.command import main; sys.argv[0] = "colcon"; sys.exit(main())' \
    --log-base "$ws/log" build --base-paths src --executor sequential \
    --cmake-args -DPython3_EXECUTABLE="$venv/bin/python" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release \
    >"$ws/colcon.log" 2>&1; then
  tail -n 60 "$ws/colcon.log" >&2
  echo "colcon_check: colcon build FAILED (workspace $ws)" >&2
  trap - EXIT
  exit 1
fi
echo "colcon_check: colcon build of msg_defs + phaser_ros took $((SECONDS - start)) s"

# The install space, as `source install/setup.bash` would set it (no ros2cli here).
inst=$ws/install
export AMENT_PREFIX_PATH=$inst/phaser_ros:$inst/msg_defs:$venv
export PYTHONPATH=$inst/phaser_ros/lib/python3.11/site-packages:$inst/msg_defs/lib/python3.11/site-packages
export LD_LIBRARY_PATH=$inst/msg_defs/lib
"$venv/bin/python" - "$inst" <<'PY'
import os
import sys

from ament_index_python.packages import get_package_prefix, get_package_share_directory

inst = sys.argv[1]
prefix = get_package_prefix("phaser_ros")
assert prefix == os.path.join(inst, "phaser_ros"), prefix
share = get_package_share_directory("phaser_ros")
assert os.path.isfile(os.path.join(share, "package.xml")), share
exes = sorted(os.listdir(os.path.join(prefix, "lib", "phaser_ros")))
for exe in ("actuator", "controller", "monitor", "setpoint"):
    path = os.path.join(prefix, "lib", "phaser_ros", exe)
    assert os.path.isfile(path) and os.access(path, os.X_OK), path
import msg_defs.msg as m

assert m.__file__.startswith(os.path.join(inst, "msg_defs")), m.__file__
m.ControllerState(phaser_angle_deg=1.0)
import phaser_ros

assert phaser_ros.__file__.startswith(prefix), phaser_ros.__file__
print("colcon_check: ros2-run layout OK:", ", ".join(exes))
print("colcon_check: msg_defs from", os.path.dirname(m.__file__))
print("colcon_check: share", share, "holds", ", ".join(sorted(os.listdir(share))))
PY
# The installed executable itself runs (phaser-ros --help needs no ROS graph).
"$inst/phaser_ros/lib/phaser_ros/phaser-ros" --help >/dev/null
head -n 1 "$inst/phaser_ros/lib/phaser_ros/controller" | grep -qxF "#!$venv/bin/python"
echo "colcon_check: $inst/phaser_ros/lib/phaser_ros/phaser-ros --help runs; OK"
