"""Checks of a colcon install space (run by tools/colcon_check.sh after the README's block).

Runs in the environment ``source install/setup.bash`` gave: the ament index
must resolve phaser_ros and msg_defs to the install space, ``ros2 run``'s
look-up must find exactly the four nodes in ``lib/phaser_ros`` (the
``phaser-ros`` tool in ``bin``), ``ros2 launch phaser_ros
phaser_demo.launch.py``'s look-up (``os.walk`` of the share folder) must find
the launch file, and msg_defs / phaser_ros must import from the install space.
Usage: ``python tools/colcon_check_install.py INSTALL VENV``.
"""

import os
import subprocess
import sys

from ament_index_python.packages import get_package_prefix, get_package_share_directory

NODES = ["actuator", "controller", "monitor", "multi_actuator", "multi_controller",
         "multi_monitor", "setpoint"]


def main() -> int:
    inst, venv = sys.argv[1], sys.argv[2]
    prefix = get_package_prefix("phaser_ros")
    assert prefix == os.path.join(inst, "phaser_ros"), prefix
    share = get_package_share_directory("phaser_ros")
    assert os.path.isfile(os.path.join(share, "package.xml")), share
    lib = os.path.join(prefix, "lib", "phaser_ros")
    exes = sorted(f for f in os.listdir(lib) if os.access(os.path.join(lib, f), os.X_OK))
    assert exes == NODES, exes
    with open(os.path.join(lib, "controller")) as fh:
        assert fh.readline().strip() == f"#!{venv}/bin/python"
    found = [os.path.join(r, f) for r, _, files in os.walk(share) for f in files
             if f == "phaser_demo.launch.py"]
    assert len(found) == 1, found
    tool = os.path.join(prefix, "bin", "phaser-ros")
    done = subprocess.run([tool, "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "usage" in done.stdout.lower(), done.stderr

    import msg_defs.msg as m

    assert m.__file__.startswith(os.path.join(inst, "msg_defs")), m.__file__
    m.ControllerState(phaser_angle_deg=1.0)
    import phaser_ros

    assert phaser_ros.__file__.startswith(prefix), phaser_ros.__file__
    print("colcon_check: ros2 run layout OK: lib/phaser_ros holds", ", ".join(exes),
          "; bin/phaser-ros --help runs")
    print("colcon_check: ros2 launch finds", found[0])
    print("colcon_check: msg_defs from", os.path.dirname(m.__file__))
    print("colcon_check: share", share, "holds", ", ".join(sorted(os.listdir(share))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
