#!/usr/bin/env bash
# Build the msg_defs rosidl interface package with the ROS wheels in the venv
# and install it into the venv (libraries in .venv/lib, Python package in
# site-packages, ament index and CMake config in .venv/share).
#
# Usage: tools/build_msg_defs.sh        (normally run by `make venv`)
# Env:   VENV (default <repo>/.venv), JOBS (parallel compile jobs, default 2).
#
# CMake, a C/C++ compiler and the venv's python are all it uses; the build tree
# is <repo>/build/msg_defs (incremental: a rebuild only recompiles what changed).
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv=${VENV:-$root/.venv}
src=$root/msg_defs
build=$root/build/msg_defs
py=$venv/bin/python

# Use only the venv's ROS, never a sourced /opt/ros install.
unset _ROS_WHEELS_BOOTSTRAP_COMPLETE PYTHONPATH CMAKE_PREFIX_PATH COLCON_PREFIX_PATH
export AMENT_PREFIX_PATH=$venv
export PATH=$venv/bin:$PATH

# The wheels' exported CMake targets name the build machine's include dirs.
"$py" "$root/tools/fix_cmake_paths.py"

# A build tree configured for another source directory (a moved repo) is stale.
if [[ -f $build/CMakeCache.txt ]] && ! grep -qxF "CMAKE_HOME_DIRECTORY:INTERNAL=$src" "$build/CMakeCache.txt"; then
  rm -rf "$build"
fi
mkdir -p "$build"

run() {  # run a step with its output in a log; show the log's tail on failure
  local log=$build/$1.log; shift
  if ! "$@" >"$log" 2>&1; then
    echo "build_msg_defs: '$*' failed; last lines of $log:" >&2
    tail -n 40 "$log" >&2
    exit 1
  fi
}
run configure cmake -S "$src" -B "$build" \
  -DCMAKE_BUILD_TYPE=Release \
  -DCMAKE_INSTALL_PREFIX="$venv" \
  -DCMAKE_PREFIX_PATH="$venv" \
  -DPython3_EXECUTABLE="$py" \
  -DBUILD_TESTING=OFF
run build cmake --build "$build" -j "${JOBS:-2}"
run install cmake --install "$build"

"$py" -c 'import msg_defs.msg as m; m.StampedScalar(); m.ControllerState(); m.HysteresisMetrics()'
echo "build_msg_defs: msg_defs built and installed into $venv"
