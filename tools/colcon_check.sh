#!/usr/bin/env bash
# Check the ROS-install path exactly as the README gives it: run the README's
# colcon block (section "Running on a ROS 2 Jazzy install", the bash block
# after the "colcon-check:" comment) as written, with the venv's ROS wheels
# standing in for /opt/ros/jazzy, then check the install space it produced:
# the ament index resolves `ros2 run phaser_ros <exe>` to the nodes (only),
# `ros2 launch phaser_ros phaser_demo.launch.py` finds the launch file, and
# msg_defs and phaser_ros import from the install space.
#
# Usage: tools/colcon_check.sh   (or `make colcon-check`; needs `make venv` first)
# Env:   VENV (default <repo>/.venv), KEEP=1 keeps the workspace.
#
# What is substituted in the block, and nothing else:
#   * HOME is a temp dir, so ~/ws is a fresh workspace;
#   * "<this repo>" is this checkout (git clone takes its HEAD: commit first);
#   * "source /opt/ros/jazzy/setup.bash" sources a stand-in that puts the
#     venv on AMENT_PREFIX_PATH/CMAKE_PREFIX_PATH and `colcon` on PATH
#     (colcon from <repo>/build/colcon-venv, run by the venv's python so the
#     installed scripts' shebang has rclpy, as /usr/bin/python3 on a ROS
#     install; CMake told the venv's python through COLCON_DEFAULTS_FILE).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${VENV:-$root/.venv}
cvenv=$root/build/colcon-venv
export PIP_CACHE_DIR=${PIP_CACHE_DIR:-$root/.cache/pip}
export PIP_DISABLE_PIP_VERSION_CHECK=1
unset _ROS_WHEELS_BOOTSTRAP_COMPLETE PYTHONPATH CMAKE_PREFIX_PATH COLCON_PREFIX_PATH LD_LIBRARY_PATH \
  AMENT_PREFIX_PATH

if [[ ! -x $cvenv/bin/colcon ]] || [[ $root/requirements-colcon.txt -nt $cvenv/bin/colcon ]]; then
  python=$(readlink -f "$venv/bin/python")  # the same base CPython 3.11
  "$python" -m venv "$cvenv"
  "$cvenv/bin/python" -m pip install -q -r "$root/requirements-colcon.txt" \
    2> >(grep -v 'is ignored: it is neither a file nor a directory' >&2 || true)
  touch "$cvenv/bin/colcon"
fi
if [[ -n $(git -C "$root" status --porcelain --untracked-files=no) ]]; then
  echo "colcon_check: note: uncommitted changes are not checked (the README's git clone takes HEAD)" >&2
fi

ws=$(mktemp -d "${TMPDIR:-/tmp}/phaser_ros-colcon.XXXXXX")
if [[ ${KEEP:-0} != 1 ]]; then trap 'rm -rf "$ws"' EXIT; fi
mkdir -p "$ws/home" "$ws/bin"
"$venv/bin/python" "$root/tools/fix_cmake_paths.py" >/dev/null

# the README block
block=$(awk '/<!-- colcon-check:/ {found=1} found && /^```bash/ {inside=1; next}
             inside && /^```/ {exit} inside {print}' "$root/README.md")
if [[ -z $block ]] || ! grep -q '^colcon build' <<<"$block"; then
  echo "colcon_check: no colcon block found in README.md" >&2
  exit 1
fi

# the stand-in for /opt/ros/jazzy/setup.bash
colcon_site=$("$cvenv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
cat >"$ws/bin/colcon" <<SH
#!/usr/bin/env bash
PYTHONPATH=$colcon_site\${PYTHONPATH:+:\$PYTHONPATH} exec "$venv/bin/python" -c \
  'import sys; from colcon_core.command import main; sys.argv[0] = "colcon"; sys.exit(main())' "\$@"
SH
chmod +x "$ws/bin/colcon"
cat >"$ws/colcon-defaults.yaml" <<YAML
build:
  executor: sequential
  cmake-args: ["-DPython3_EXECUTABLE=$venv/bin/python", "-DBUILD_TESTING=OFF", "-DCMAKE_BUILD_TYPE=Release"]
YAML
cat >"$ws/ros-setup.bash" <<SH
export AMENT_PREFIX_PATH=$venv CMAKE_PREFIX_PATH=$venv PATH=$ws/bin:\$PATH
export COLCON_HOME=$ws/.colcon COLCON_DEFAULTS_FILE=$ws/colcon-defaults.yaml COLCON_LOG_PATH=$ws/log
SH

script=$ws/readme-block.bash
{
  echo 'set -eo pipefail'
  sed -e "s|<this repo>|$root|g" -e "s|^\(.*\)source /opt/ros/jazzy/setup.bash|\1source $ws/ros-setup.bash|" <<<"$block"
  # the checks, in the environment the block left (install/setup.bash sourced)
  echo "exec \"$venv/bin/python\" \"$root/tools/colcon_check_install.py\" \"\$HOME/ws/install\" \"$venv\""
} >"$script"
start=$SECONDS
if ! HOME=$ws/home bash "$script" >"$ws/readme-block.log" 2>&1; then
  tail -n 60 "$ws/readme-block.log" >&2
  echo "colcon_check: the README's colcon block FAILED (workspace $ws, script $script)" >&2
  trap - EXIT
  exit 1
fi
grep '^colcon_check:' "$ws/readme-block.log"
echo "colcon_check: README block + checks took $((SECONDS - start)) s; OK"
